# Agent node parameters (ros2 run morl_control agent --ros-args --params-file config/agent.yaml).
# Learner settings carry the names of morl_control.learning.nfq.LearnerConfig; those not set here take the
# values of learner_preset: '' = the learner's defaults (config/learner.yaml), 'paper' = the seed paper's
# settings (config/learner_paper.yaml). `agent --help` lists every one.
/**:
  ros__parameters:
    learner_preset: ""         # '' (the defaults) | paper
    variant: morl              # morl | baseline | relabelled | weight_conditioned
    update: off_policy         # off_policy | on_policy
    w_infeed: 5.0              # initial weights (a latched morl/weights sample overrides them)
    w_thickness: 5.0
    seed: 0
    process_config_path: ""  # the process YAML the press uses (its BHF levels); "" = the default process
    background_retrain: true
    retrain_mode: thread       # thread (fastest on 2 cores) | process: a worker process fits (no GIL sharing)
    checkpoint_path: runs/{node}/checkpoint.pt   # {node}: the namespace and name, e.g. runs/cell1/agent/
    checkpoint_period: 100
    resume: true
    take_checkpoint_learner: false  # true: run a checkpoint's learner even where it differs from these settings
    log_path: "runs/{node}/agent-{stamp}.mcap"
    log_fsync: false
    log_rotate_episodes: 0     # 0 = one log file per run; N = new part <stem>.partNNN.mcap every N episodes
    episode_timeout_s: 5.0     # discard an unfinished episode after this long without a press message
    weights_discovery_s: 1.0   # listen for latched weights before controlling
    weights_key_file: ""       # HMAC key: only signed morl/weights are taken (morl-reconfigure --key-file)
    stats_path: ""
