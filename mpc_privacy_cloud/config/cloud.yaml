# Parameters of the cloud node (solves whatever QP it receives).
cloud:
  ros__parameters:
    eps: 1.0e-9                  # Clarabel gap and feasibility tolerances
    max_iter: 200
    time_budget: 0.0             # seconds per solve (0 = no limit); exceeding it gives STATUS_MAX_TIME
    direct_solve_method: qdldl   # qdldl | faer
