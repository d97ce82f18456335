models:
  - model: orca
    parameters:
      weight: 0.6
  - model: chatml # its own tokenizer: lacks the last three words of llama2's
    parameters:
      weight: 0.4
merge_method: task_arithmetic
base_model: llama2
tokenizer_source: base
dtype: float32
