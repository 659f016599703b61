# Parameters of the cloud node (solves whatever QP it receives).
cloud:
  ros__parameters:
    # QP back-end: clarabel (interior point; any convex QP; the default) | daqp (dual active set:
    # exact on its active set and 100-1000x faster on the dense transformed QPs, but it needs a
    # positive definite H; a structure it refuses is solved with clarabel, and the separate form
    # always uses clarabel). QPSolution.solver names the back-end that answered.
    solver: clarabel
    eps: 1.0e-9                  # Clarabel gap and feasibility tolerances (daqp: primal feasibility tolerance)
    max_iter: 200                # Clarabel: interior-point iterations; daqp: working-set changes
    time_budget: 0.0             # seconds per solve (0 = no limit); exceeding it gives STATUS_MAX_TIME
    direct_solve_method: qdldl   # qdldl | faer
