# Press node parameters (ros2 run morl_control press --ros-args --params-file config/press.yaml).
/**:
  ros__parameters:
    episodes: 0              # 0 = run until stopped
    first_episode: -1        # -1 = continue from the agent's morl/status next_episode (0 without one)
    seed: 0                  # -1 = nondeterministic
    mode: lockstep           # lockstep | timed
    period_s: 0.05           # timed mode: stage duration = command deadline
    safe_bhf_kN: 80.0        # timed mode: BHF held when a command misses its deadline
    resend_s: 1.0            # lockstep: re-send the pending observation after this long
    wait_for_agent_s: 0.0    # 0 = wait for a controller forever
    agent_node: ""           # e.g. /agent: only that node commands; "" = the first publisher of a valid command
    process_config_path: ""  # YAML of sim_node.process.ProcessConfig; "" = the defaults
    backend: fast            # fast (reduced model) | fem (CalculiX FE reference: lockstep, minutes per stage)
    fem_config_path: ""      # backend fem: FE-only settings (mesh, solver), e.g. data/fe/cax8/fem.yaml
    fem_cache_dir: ""        # backend fem: result cache; "" = $MORL_FEM_CACHE or ~/.cache/morl_control/fem
