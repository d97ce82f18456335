models:
  - model: orca
    parameters:
      weight: 0.3
  - model: platypus
    parameters:
      weight: 0.7
merge_method: nuslerp
base_model: llama2
parameters:
  nuslerp_flatten: false
dtype: float32
