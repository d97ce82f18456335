models:
  - model: orca
  - model: platypus
merge_method: slerp
base_model: orca
parameters:
  t: [0, 0.25, 1]
dtype: float32
