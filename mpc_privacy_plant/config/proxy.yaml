# Parameters of the proxy node (the key holder). The key seed is NOT a parameter: keys come from
# OS entropy, or from the file named by seed_file for a reproducible experiment.
proxy:
  ros__parameters:
    model_file: ""
    scenario: ""
    horizon: 20                  # prediction horizon N
    mechanism: affine_permuted   # see README "Mechanisms"
    key_distribution: paper      # paper (uniform in [-1e3, 1e3]) | orthogonal (bounded condition number)
    rekey_every: 0               # renew (R, r, P) every this many instances (0 = never)
    local_polish: false          # true: re-solve locally (polish) instead of verifying the cloud's KKT certificate
    solution_timeout: 1.0        # seconds to wait for the cloud before the fallback input
    seed_file: ""
    # The gateway between two DDS domains (issue 14); launch files set the domains.
    plant_domain_id: -1          # plant side (-1 = ROS_DOMAIN_ID); always LOCALHOST, never a static peer
    cloud_domain_id: -1          # cloud side, only the cloud topics (-1 = the plant domain: no boundary)
    cloud_discovery_range: LOCALHOST  # ROS_AUTOMATIC_DISCOVERY_RANGE of the cloud side
    cloud_static_peers: ""       # ROS_STATIC_PEERS of the cloud side, e.g. the cloud host's address
