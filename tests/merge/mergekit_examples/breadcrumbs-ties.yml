models:
  - model: orca
    parameters:
      weight: 1.0
      density: 0.5
      gamma: 0.05
  - model: platypus
    parameters:
      weight: 0.6
      density: [0.3, 0.8]
      gamma: 0.02
merge_method: breadcrumbs_ties
base_model: llama2
parameters:
  normalize: true
  rescale: true
dtype: float32
