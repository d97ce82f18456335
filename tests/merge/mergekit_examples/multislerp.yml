models:
  - model: orca
    parameters:
      weight: 1.0
  - model: platypus
    parameters:
      weight: [0.2, 0.8]
  - model: wizardlm
    parameters:
      weight: 0.5
merge_method: multislerp
base_model: llama2
dtype: float32
