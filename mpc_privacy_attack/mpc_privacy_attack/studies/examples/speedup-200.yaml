# 200 cells (5 plant classes x 4 mechanisms x 10 seeds, N = 20, 12 closed-loop steps): the study whose
# speed-up on 2 Dask workers against 1 the notes report. Re-measure with
#   mpc-privacy study speedup-200.yaml --out runs/s1 --workers 1 --no-progress
#   mpc-privacy study speedup-200.yaml --out runs/s2 --workers 2 --no-progress
# (a fresh --out each time: an existing one is resumed, and then nothing is computed).
name: speedup-200
plants:
  - class: random_stable
  - class: random_stable_m_ne_p
  - class: cb_zero
  - class: complex_pairs
  - class: non_minimal
mechanisms: [affine_permuted, dense_permuted, affine, separate]
horizons: [20]
seeds: 10
steps: 12
