slices:
  - sources:
      - model: phi2-a
        layer_range: [0, 3]
      - model: phi2-b
        layer_range: [0, 3]
  - sources:
      - model: phi2-a
        layer_range: [3, 6]
      - model: phi2-b
        layer_range: [3, 6]
merge_method: slerp
base_model: phi2-a
parameters:
  t:
    - filter: self_attn
      value: [0, 0.5, 0.3, 0.7, 1]
    - filter: fc1
      value: [1, 0.5, 0.7, 0.3, 0]
    - filter: fc2
      value: [0.8, 0.2]
    - filter: final_layernorm
      value: 0.1
    - value: 0.5
dtype: float32
