# Every plant class of mpc_privacy_attack.studies.plant_classes against the dense and separate
# mechanisms, with and without rekeying: how often does the cloud learn the spectrum?
#   mpc-privacy study classes.yaml --out runs/study-classes
name: plant-classes
plants:
  - class: random_stable
  - class: random_stable_m_ne_p
  - class: equal_widths
  - class: partial_equal_widths
  - class: asymmetric_boxes
  - class: cb_zero
  - class: cb_cab_zero
  - class: repeated_poles
  - class: clustered_poles
  - class: jordan_block
  - class: complex_pairs
  - class: marginally_stable
  - class: non_minimal
  - model: default
mechanisms: [affine_permuted, affine_permuted_rekeyed, dense_permuted, separate, separate_lifted]
horizons: [20]
rekey_every: [null, 2]
seeds: 5
steps: 12
