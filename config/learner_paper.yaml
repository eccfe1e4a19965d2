# The seed paper's MORL-NFQ learner (LearnerConfig.paper(), the preset `preset: paper`): the settings the
# study reproduces the paper with. docs/decisions/learner.md gives each choice; docs/learner.md measures
# them against the defaults (config/learner.yaml).
variant: morl
update: off_policy
off_policy_max: componentwise
scalarization: harmonic
state: row                    # the stage's observation row only
input_scaling: range          # observation ranges (process config) only
action_input: bhf             # the candidate BHF / 140 kN
hidden_layers: [[5], [10, 10], [50, 50], [50, 50], [50, 50]]
retrain_every: 50
learning_rate: 0.7
discount: 1.0
epsilon0: 0.1
epsilon_decay: 0.001
epsilon_index: task
random_ties: true
reward_scale: 10.0
ensemble: 1
exploration_bonus: 0.0
pessimism: 0.0
target_clip: false
warm_start: false
lbfgs: {max_iter: 50, history_size: 10, tolerance_grad: 1.0e-06, tolerance_change: 1.0e-09, max_line_search: 10,
        armijo_c1: 0.0001}
