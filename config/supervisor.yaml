# Supervisor node (underground_ros/ros/nodes/supervisor.py). Section `supervisor` is
# core.supervisor.SupervisorParams (also read by the in-process combined controller).
/**:
  ros__parameters:
    use_sim_time: true
    supervisor:
      threshold: 3.12       # Table II: normalised OOD score (log space) above which safety takes over
      hysteresis: 0.5       # not in the paper: learned resumes only below threshold - hysteresis
      min_safety_s: 1.0     # not in the paper: safety keeps the vehicle at least this long [s]
      stale_after_s: 0.1    # realtime: a command older than this is stale [s, sim]
    policy: combined        # combined, flowmppi, mppi or safety
    world: ""               # picks the OOD monitor's shipped model when model_dir is empty
    model_dir: ""
    score_all_modes: true   # publish /ood/score in every policy when a model is available
    realtime: false
    answer_timeout_s: 60.0  # lock-step: drop a controller silent this long [s, wall] (plans take seconds)
    heartbeat_timeout_s: 10.0 # drop a controller whose node sent no /diagnostics this long: dead, or hung [s, wall];
                            # a busy step blocks its node's heartbeat too (3 s dropped MPPI in the e2e flight)
    resend_after_s: 2.0     # lock-step: ask again after this long [s, wall]
    retry_after_s: 1.0      # try a dropped controller again after this long [s, sim]
