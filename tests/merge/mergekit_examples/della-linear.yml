models:
  - model: orca
    parameters:
      weight: 0.5
      density: 0.6
      epsilon: 0.1
  - model: platypus
    parameters:
      weight: 0.5
      density: 0.6
merge_method: della_linear
base_model: llama2
parameters:
  lambda: 1.0
dtype: float32
