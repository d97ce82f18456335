models:
  - model: orca
  - model: platypus
  - model: wizardlm
merge_method: model_stock
base_model: llama2
dtype: float32
