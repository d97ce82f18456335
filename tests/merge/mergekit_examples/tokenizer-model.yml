models:
  - model: orca
    parameters:
      weight: 0.5
  - model: chatml
    parameters:
      weight: 0.3
  - model: hermes
    parameters:
      weight: 0.2
merge_method: linear
tokenizer_source: chatml
dtype: float32
