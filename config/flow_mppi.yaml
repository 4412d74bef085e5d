# FlowMPPI (paper III-B, Table II). ROS 2 params-file layout; the core reads section `flow_mppi`.
# The cost weights are MPPI's (config/mppi.yaml, section `cost`): one cost for both controllers
# and for training. The network sizes live in each model's manifest (models/NAME/manifest.json).
/**:
  ros__parameters:
    world: ""          # the node's model: the world's shipped one when model_dir is empty
    model_dir: ""
    flow_mppi:
      samples: 1024      # K (Table II)
      temperature: 20.0  # lambda (Table II), as softmax(-(C - min C) / lambda)
      warm_std: 0.5      # not in the paper: samples about the warm start are N(Y_w, warm_std^2) in flow coordinates (logits).
                         # 1.0 before: train.py's first 16 Block hops at K = 128 (fly_hops.py) held their goal 9 times with 0.5, 5 with 1.0
      proposal_fraction: 0.5  # not in the paper: share of the K samples drawn from the flow itself (z ~ N(0, I)); the rest about the warm start
      warm_only_radius: 1.0    # not in the paper: within this distance of the goal [m] every sample is drawn about the warm start;
                               # the flow's samples held a vehicle 0.2 m above a Chamber goal (outside r/2) until the time limit
      settle_radius: 0.5       # not in the paper: within this distance of the goal [m] the spread about the warm start is
      settle_warm_std: 0.3     # this (about 0.28 in commands, as MPPI's settling sigma)
      sampling_dtype: auto     # auto (bfloat16 where the CPU multiplies it natively: AMX-BF16 or AVX512-BF16; else float32),
                               # float32 or bfloat16: the precision of the flow's matrix products only (see flow_mppi.py)
