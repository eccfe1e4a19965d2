# MORL-NFQ learner defaults (read by morl_control.learning.nfq.LearnerConfig.from_yaml / from_dict): the
# paper's method with the changes docs/learner.md measures. The paper's own settings: config/learner_paper.yaml
# (`preset: paper`). docs/decisions/learner.md gives the reasons.
variant: morl                 # morl | baseline | relabelled | weight_conditioned
update: off_policy            # off_policy (Q-learning target) | on_policy (SARSA, a' sampled)
off_policy_max: scalarized    # scalarized (a' = argmax f(Q_t+1, w)) | componentwise (paper)
scalarization: harmonic       # harmonic (paper) | arithmetic
state: history                # history: the episode's observation rows 0..t | row: row t only (paper)
input_scaling: data           # data: state inputs standardized over D at each fit | range: ranges only (paper)
action_input: one_hot         # one_hot: one network input per action | bhf: the candidate BHF / 140 kN (paper)
hidden_layers:                # per stage t = 0..4 (paper: 5 | 10,10 | 50,50 x3)
  - [5]
  - [10, 10]
  - [20, 20]
  - [20, 20]
  - [20, 20]
retrain_every: 50             # J: episodes between full re-trainings
learning_rate: 0.7            # alpha in Q <- (1 - alpha) Q_old + alpha * target
discount: 1.0                 # gamma (fixed horizon, terminal rewards)
epsilon0: 0.2                 # epsilon_i = epsilon0 * exp(-epsilon_decay * i) (paper: 0.1)
epsilon_decay: 0.001
epsilon_index: task           # task: i restarts at each reconfiguration | global
random_ties: true             # break exact ties of the explorative policy at random (learner RNG)
reward_scale: 10.0            # targets are divided by this before fitting (rewards lie in [0, 10])
ensemble: 5                   # networks per stage from independent inits, Q = their mean (paper: 1)
exploration_bonus: 0.0        # optimism b: explorative choices by H(mean + b std of the members' Q); 0 = off
pessimism: 0.5                # caution p: goal-policy choices (and the target's a') by H(mean - p std) (paper: 0)
target_clip: false            # clip targets to [0, reward_scale]
warm_start: true              # each fit starts from the installed networks (paper: from scratch)
weight_grid:                  # weights the weight-conditioned variant relabels D over (w_infeed, w_thickness)
  - [9.0, 1.0]
  - [8.0, 2.0]
  - [7.0, 3.0]
  - [6.0, 4.0]
  - [5.0, 5.0]
  - [4.0, 6.0]
  - [3.0, 7.0]
  - [2.0, 8.0]
  - [1.0, 9.0]
torch_threads: 1              # intra-op threads while fitting/acting (1: batch-size independent results)
lbfgs:
  max_iter: 150               # per network and fit (paper preset: 50)
  history_size: 10
  tolerance_grad: 1.0e-06
  tolerance_change: 1.0e-09
  max_line_search: 10
  armijo_c1: 0.0001
