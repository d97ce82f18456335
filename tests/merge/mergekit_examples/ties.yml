models:
  - model: orca
    parameters:
      density: [1, 0.7, 0.1] # density gradient
      weight: 1.0
  - model: platypus
    parameters:
      density: 0.5
      weight: [0, 0.3, 0.7, 1] # weight gradient
  - model: wizardmath
    parameters:
      density: 0.33
      weight:
        - filter: mlp
          value: 0.5
        - value: 0
merge_method: ties
base_model: llama2
parameters:
  normalize: true
  int8_mask: true
dtype: float32
