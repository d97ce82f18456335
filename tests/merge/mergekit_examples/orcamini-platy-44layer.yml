slices:
  - sources:
    - model: orca
      layer_range: [0, 4]
  - sources:
    - model: platypus
      layer_range: [2, 6]
merge_method: passthrough
dtype: float32
