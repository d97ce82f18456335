models:
  - model: orca
    parameters:
      weight: 1.0
  - model: wizardlm
    parameters:
      weight: 0.3
  - model: platypus
    parameters:
      weight: 0.5
merge_method: linear
dtype: float32
