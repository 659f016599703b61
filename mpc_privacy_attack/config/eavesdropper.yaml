# Parameters of the eavesdropper node (sees exactly what the cloud sees).
eavesdropper:
  ros__parameters:
    ground_truth_model_file: ""  # evaluate the estimates against this model ('' = no evaluation)
    state_dimension: 0           # n if the cloud knows it (0 = chosen from singular-value gaps)
    log_every: 50                # a compact log line every this many estimates of an attack
