models:
  - model: mistral-instruct
    parameters:
      density: 0.5
      weight: 0.5
  - model: biomistral
    parameters:
      density: 0.5
      weight: 0.5
merge_method: ties
base_model: mistral-base
parameters:
  normalize: false
  int8_mask: true
dtype: float32
