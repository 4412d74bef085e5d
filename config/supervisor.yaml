# Supervisor node (underground_ros/ros/nodes/supervisor.py). Section `supervisor` is
# core.control.supervisor.SupervisorParams (also read by the in-process combined controller).
/**:
  ros__parameters:
    use_sim_time: true
    supervisor:
      threshold: 3.12       # Table II: normalised OOD score (log space) above which safety takes over
      hysteresis: 0.5       # not in the paper: learned resumes only below threshold - hysteresis
      min_safety_s: 1.0     # not in the paper: safety keeps the vehicle at least this long [s]
      stale_after_s: 0.1    # realtime: a command older than this is stale [s, sim]
    # The in-process combined controller and its variants (core/control/learned.py; not in the
    # paper). The file holds the plain combined controller's; combined-calibrated sets
    # false_alarm_rate to variant_false_alarm_rate, combined-checked also turns on the predictive check.
    combined:
      false_alarm_rate: 0.0   # calibrate the threshold to this held-out false-alarm rate (0 = the fixed threshold)
      predictive_check: false # reject learned commands whose short rollout comes near rock
      check_steps: 20         # the check's rollout [steps] (0.5 s)
      check_margin_m: 0.1     # clearance beyond r that rollout must keep [m]
      variant_false_alarm_rate: 0.01  # what combined-calibrated and combined-checked calibrate to
    policy: combined        # combined, flowmppi, mppi, safety, or a controller plugin's name
    world: ""               # picks the OOD monitor's shipped model when model_dir is empty
    model_dir: ""
    score_all_modes: false  # true: publish /ood/score in every policy when a model is available (lock-step only;
                            # combined always scores). It costs each step about 4 ms and torch in the supervisor
    realtime: false
    torch_threads: 1        # the OOD monitor's torch threads (one: the controllers need the cores)
    answer_timeout_s: 60.0  # lock-step: drop a controller silent this long [s, wall] (plans take seconds)
    heartbeat_timeout_s: 10.0 # drop a controller whose node sent no /diagnostics this long: dead, or hung [s, wall];
                            # a busy step blocks its node's heartbeat too (3 s dropped MPPI in the e2e flight)
    resend_after_s: 2.0     # lock-step: ask again after this long [s, wall]
    retry_after_s: 1.0      # try a dropped controller again after this long [s, sim]
    retry_after_max_s: 16.0 # realtime: a controller dropped for stale commands waits twice as long after each such drop
                            # in a row, up to this, and is asked beside the flying one until it keeps up [s, sim]
    probation_steps: 8      # realtime: it keeps up when it has answered this many steps in a row, each in time
    ask_one_step_ahead: true  # realtime: step k's odometry asks for step k+1 from the predicted state (two periods per answer)
    handover_plan_wait_s: 3.0 # realtime, combined: the learned controller flies on after a handover until the safety plan
                            # is in, at most this long [s, sim] (0: the safety controller's braking hover at once)
