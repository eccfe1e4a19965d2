# The paper's study exactly (section IV, Fig. 3-5), as config/study_paper_core.yaml, on the fast
# model calibrated to the CalculiX reference (config/process_calibrated.yaml, fitted by
#   morl-fe-validate --data data/fe/cax8 --calibrate --fit-kinds constant,random --hold-out "random0[2-3]";
#   report data/fe/cax8/validation).
# Run with
#   morl-study config/study_paper_validated.yaml --results results/paper_validated
# Every variant runs the same task sequences, friction and noise draws (paired comparison).
study:
  name: paper_validated
  seed: 2018
  experiments: 100            # per variant (paper: 100 on-policy + 100 off-policy experiments)
  tasks_per_sequence: 4       # an initial configuration and three reconfigurations (tasks a-d)
  episodes_per_task: 1000
  w_thickness_choices: [1, 2, 3, 4, 5, 6, 7, 8, 9]   # w_infeed = weight_sum - w_thickness
  weight_sum: 10.0
  distinct_consecutive: true  # a reconfiguration changes the weights (docs/decisions/study.md, ST1)
  baseline_tasks: all         # all: the baseline learns every task of each sequence from scratch
                              # (paired at every position; its 100 x 4 tasks include the paper's 100)
                              # first: only task a of each sequence (exactly 100 single tasks)
  bin_size: 250               # Fig. 4 boxes aggregate 250 episodes
  eval_episodes: 200          # greedy-policy evaluation at every bin end (0: off)
  batch_size: 50              # experiments of one variant trained together (results do not depend on it;
                              # 50 balances the weight-conditioned variant over the 2 workers)
  workers: 2                  # local worker processes
  executor: local             # local | ray
  mcap: false                 # also one MCAP per experiment in the live agent's format (~1 MB each)
variants:                     # name: learner settings that differ from `learner` below
  off_policy: {variant: morl, update: off_policy}
  on_policy: {variant: morl, update: on_policy}
  baseline: {variant: baseline, update: off_policy}      # single-objective NFQ (Dornheim 2018)
learner: {preset: paper}      # the paper's learner (config/learner_paper.yaml), plus shared overrides
process: config/process_calibrated.yaml  # the FE-calibrated fast model
