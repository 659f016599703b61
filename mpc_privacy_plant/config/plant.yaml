# Parameters of the plant node (ros2 run mpc_privacy_plant plant --ros-args --params-file plant.yaml)
plant:
  ros__parameters:
    model_file: ""          # '' = the built-in quadruple tank (Section 6)
    scenario: ""            # authors | paper; '' = the model file's own (the built-in default: authors)
    mode: lockstep          # lockstep | realtime
    deadline: 2.0           # lockstep: seconds to wait for the input of a step before holding
    time_scale: 1.0         # realtime: speed-up over the sampling period Ts
    steps: 0                # stop after this many steps (0 = run until shut down)
    wait_for_peers: true    # start once the proxy subscribes to the state and publishes inputs
