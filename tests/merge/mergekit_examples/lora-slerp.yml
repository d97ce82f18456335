slices:
  - sources:
      - model: orca
        layer_range: [0, 6]
      - model: llama2+lora-llama2 # a LoRA adapter merged into llama2 (mergekit's MODEL+LORA)
        layer_range: [0, 6]
merge_method: slerp
base_model: orca
parameters:
  t:
    - filter: self_attn
      value: [0, 0.5, 1]
    - value: 0.3
dtype: float32
