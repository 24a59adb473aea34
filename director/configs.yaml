# Configuration of director.
#
# `defaults` holds the values of the reference implementation (the paper's
# Table F.1 and the values its code uses). Presets below are applied in the order given on the
# command line (`--configs a b`), then `--key.sub value` overrides. Keys inside
# a preset may be regular expressions over dotted paths (`.*\.units: 64`);
# every key must exist in `defaults` and every value must have its type.
# docs/configs.md explains the keys that differ from the reference; docs/config_keys.md (generated from
# config_docs.yaml) describes every key.

defaults:
  task: pinpad_three
  agent: director            # director | dreamer | random
  logdir: ''                 # '' -> ./logdir/<agent>_<task>
  seed: 0
  device: auto               # auto | cpu | cuda | cuda:N
  precision: auto            # auto | '32' | bf16 (autocast); auto: bf16 where the device computes it natively
  threads: 0                 # torch threads; 0 = the cores (shared among ranks) less one per env worker process, at least 1
  compile: false             # torch.compile the RSSM steps and every network (slow first step; see docs/benchmarks.md)
  batch_size: 16             # per process: a run on N processes (torchrun) samples N x batch_size per update
  dist:                      # runs on several processes started by torchrun (docs/distributed.md)
    backend: auto            # auto | gloo | nccl; auto: NCCL when each rank has a GPU of its own, else gloo
    timeout: 600.0           # seconds a rank waits for the others before the run stops

  env:
    amount: 4
    parallel: auto           # auto | process | none; auto: none for Pin Pad, process for the rest
    repeat: 1
    size: [64, 64]
    camera: -1
    gray: false
    length: 0                # 0 = the suite's own episode length
    lives: false
    sticky: true
    episodic: true
    restart: true            # restart crashed env workers
    timeout: 120.0           # seconds an env worker may take for one step before it is restarted
    max_failures: 5          # failures of one env in a row that stop the run
    backoff: 1.0             # seconds before the second restart in a row of an env, doubling after
    again: false
    termination: false
    weaker: 1.0

  replay:
    size: 1000000            # capacity in env steps
    chunk: 64                # T
    prio_starts: 0.0
    prio_ends: 1.0

  train:
    steps: 100000000         # total env steps, summed over envs
    train_every: 16
    train_steps: 1
    train_fill: 10000
    eval_fill: 10000
    pretrain: 1
    log_every: 10000
    log_seconds: 30          # also log every 30 s; 0 = on the step clock only
    save_every: 30000        # checkpoint period
    save_seconds: 600        # also save every 10 minutes; 0 = on the step clock only
    video_every: 30000       # period of the episode videos (env 0's next episode)
    report_every: 0          # agent reports (open-loop and goal videos); 0 = with every log
    keep_checkpoints: 3
    max_nonfinite: 10        # consecutive non-finite losses before training stops
    log_keys_video: [image]
    log_keys_sum: '^$'
    log_keys_mean: '^$'
    log_keys_max: '^$'

  logger:
    outputs: [terminal, jsonl, tensorboard]   # any of terminal, jsonl, tensorboard, csv, wandb
    progress: true           # live progress bar on stderr when it is a terminal
    wandb_project: director

  # World model (docs/algorithm.md §1).
  rssm: {units: 1024, deter: 1024, stoch: 32, classes: 32, act: elu, norm: layer, initial: learned2, unimix: 0.0}
  encoder: {cnn_keys: auto, mlp_keys: auto, cnn_depth: 64, cnn_kernels: [4, 4, 4, 4], mlp_layers: 4, mlp_units: 512, act: elu, norm: layer}
  decoder: {cnn_keys: auto, mlp_keys: auto, cnn_depth: 64, cnn_kernels: [5, 5, 6, 6], mlp_layers: 4, mlp_units: 512, act: elu, norm: layer, chunk: 256}
  reward_head: {layers: 4, units: 512, act: elu, norm: layer, dist: symlog, outscale: 0.1}
  cont_head: {layers: 4, units: 512, act: elu, norm: layer, dist: binary, outscale: 0.1}
  loss_scales: {kl: 1.0, image: 1.0, vector: 1.0, reward: 1.0, cont: 1.0}
  model_opt: {lr: 1.0e-4, eps: 1.0e-6, clip: 100.0, wd: 1.0e-2, wd_pattern: kernel}
  wmkl: {impl: mult, scale: 0.1, target: 3.5, min: 1.0e-5, max: 1.0, vel: 0.1}
  wmkl_balance: 0.8
  transform_rewards: 'off'  # off | sign | tanh | symlog, applied to every reward the agent sees

  # Actor-critic (docs/algorithm.md §7), shared by worker, manager and the flat Dreamer.
  actor: {layers: 4, units: 512, act: elu, norm: layer, minstd: 0.03, maxstd: 1.0, outscale: 0.1, unimix: 0.01}
  critic: {layers: 4, units: 512, act: elu, norm: layer, dist: symlog, outscale: 0.1}
  actor_opt: {lr: 1.0e-4, eps: 1.0e-6, clip: 100.0, wd: 1.0e-2, wd_pattern: kernel}
  critic_opt: {lr: 1.0e-4, eps: 1.0e-6, clip: 100.0, wd: 1.0e-2, wd_pattern: kernel}
  actor_dist_disc: onehot
  actor_dist_cont: normal
  discount: 0.99
  imag_discount: 0.99
  imag_horizon: 16
  return_lambda: 0.95
  actor_grad_disc: reinforce
  actor_grad_cont: backprop
  slow_target: true
  slow_target_update: 100
  slow_target_fraction: 1.0
  actent: {impl: mult, scale: 3.0e-3, target: 0.5, min: 1.0e-5, max: 100.0, vel: 0.1}
  actent_norm: true
  actent_perdim: true
  advnorm: {impl: mean_std, decay: 0.99, max: 1.0e+8}
  retnorm: {impl: std, decay: 0.999, max: 100.0}
  scorenorm: {impl: 'off', decay: 0.99, max: 1.0e+8}

  # Hierarchy (docs/algorithm.md §2-§6).
  env_skill_duration: 8
  train_skill_duration: 8
  reset_goal_clock: true     # reference: false (global clock); see docs/configs.md
  greedy_manager: false      # reference: the manager samples even in eval mode
  skill_shape: [8, 8]
  goal_autoencoder: true     # false: the manager emits continuous goals (appendix B)
  manager_rews: {extr: 1.0, expl: 0.1, goal: 0.0}
  worker_rews: {extr: 0.0, expl: 0.0, goal: 1.0}
  worker_inputs: [deter, stoch, goal]
  worker_report_horizon: 64
  goal_reward: cosine_max
  goal_encoder: {layers: 4, units: 512, act: elu, norm: layer, dist: onehot, outscale: 0.1, unimix: 0.0}
  goal_decoder: {layers: 4, units: 512, act: elu, norm: layer, dist: mse, outscale: 0.1}
  goal_beta: {impl: mult, scale: 0.0, target: 10.0, min: 1.0e-5, max: 1.0, vel: 0.1}
  goal_opt: {lr: 1.0e-4, eps: 1.0e-6, clip: 100.0, wd: 1.0e-2, wd_pattern: kernel}
  vae_replay: true
  goal_kl: true
  expl_rew: adver
  adver_impl: squared
  manager_actent: 0.5
  manager_delta: false

# Accepted values of every numeric key (each element, for lists): '[a, b]' includes its ends,
# '(a, b)' excludes them, inf is unbounded, and a range with an open end at inf still refuses
# inf and NaN. A key may be a regular expression over dotted paths; an exact key wins over a
# pattern, and the first pattern that matches wins over later ones.
ranges:
  seed: '[0, 4294967296)'         # 2**32: a seed that every generator takes (numpy's RandomState the fewest)
  threads: '[0, inf)'            # 0: the default number of threads
  batch_size: '[1, inf)'
  dist.timeout: '(0, inf)'
  env.amount: '[1, inf)'
  env.repeat: '[1, inf)'
  env.size: '[1, inf)'
  env.camera: '[-1, inf)'        # -1: the suite's default camera
  env.length: '[0, inf)'         # 0: the suite's own episode length
  env.timeout: '(0, inf)'
  env.max_failures: '[1, inf)'
  env.backoff: '[0, inf)'
  env.weaker: '[0, inf)'
  replay.size: '[1, inf)'
  replay.chunk: '[2, inf)'
  replay.prio_.*: '[0, inf)'
  train.steps: '[1, inf)'
  train.train_every: '[1, inf)'
  train.train_steps: '[1, inf)'
  train.train_fill: '[0, inf)'
  train.eval_fill: '[0, inf)'    # 0: no eval replay
  train.pretrain: '[0, inf)'
  train.log_every: '[1, inf)'
  train.save_every: '[1, inf)'
  train.log_seconds: '[0, inf)'     # 0: on the step clock only
  train.save_seconds: '[0, inf)'    # 0: on the step clock only
  train.video_every: '[0, inf)'  # 0: no episode videos
  train.report_every: '[0, inf)' # 0: with every log
  train.keep_checkpoints: '[1, inf)'
  train.max_nonfinite: '[1, inf)'
  rssm.unimix: '[0, 1)'
  rssm\..*: '[1, inf)'
  .*\.cnn_depth: '[1, inf)'
  .*\.cnn_kernels: '[1, inf)'
  .*layers: '[0, inf)'
  .*units: '[1, inf)'
  .*\.outscale: '[0, inf)'
  .*\.unimix: '[0, 1)'
  loss_scales\..*: '[0, inf)'
  decoder\.chunk: '[0, inf)'        # 0: all frames at once
  .*_opt\.lr: '(0, inf)'
  .*_opt\.eps: '(0, inf)'
  .*_opt\.clip: '[0, inf)'     # 0: no clipping
  .*_opt\.wd: '[0, inf)'
  (wmkl|actent|goal_beta)\.target: '(-inf, inf)'
  (wmkl|actent|goal_beta)\.(scale|min|max|vel): '[0, inf)'
  wmkl_balance: '[0, 1]'
  actor\.(minstd|maxstd): '(0, inf)'
  discount: '(0, 1]'
  imag_discount: '(0, 1]'
  imag_horizon: '[1, inf)'
  return_lambda: '[0, 1]'
  slow_target_update: '[1, inf)'
  slow_target_fraction: '(0, 1]'
  (adv|ret|score)norm\.decay: '[0, 1)'
  (adv|ret|score)norm\.max: '(0, inf)'
  (env|train)_skill_duration: '[1, inf)'
  skill_shape: '[1, inf)'
  (manager|worker)_rews\..*: '(-inf, inf)'
  worker_report_horizon: '[1, inf)'
  manager_actent: '(-inf, inf)'

# ---------------------------------------------------------------------------
# Sizes.

# Trains on a 2-core CPU: deter 256, RSSM units 256, 16x16 latents,
# every MLP 2x256, CNN depth 16, goal codes 8x8, batch 16, chunk 64, horizon 16.
small:
  rssm: {units: 256, deter: 256, stoch: 16, classes: 16}
  encoder: {cnn_depth: 16, mlp_layers: 2, mlp_units: 256}
  decoder: {cnn_depth: 16, mlp_layers: 2, mlp_units: 256}
  '.*\.layers': 2
  '.*\.units': 256
  env.amount: 4
  train.train_fill: 5000
  train.eval_fill: 1000
  train.log_every: 2000
  train.save_every: 10000
  train.video_every: 10000
  train.report_every: 10000
  replay.size: 500000

# Used to compare throughput with other implementations (docs/benchmarks.md).
bench_medium:
  task: pinpad_five
  rssm: {units: 256, deter: 256, stoch: 32, classes: 32}
  encoder: {cnn_depth: 32, mlp_layers: 2, mlp_units: 256}
  decoder: {cnn_depth: 32, mlp_layers: 2, mlp_units: 256}
  '.*\.layers': 2
  '.*\.units': 256
  batch_size: 16
  replay.chunk: 64
  imag_horizon: 16
  train.train_every: 16
  env.amount: 4
  encoder.cnn_keys: 'image'
  encoder.mlp_keys: '$^'
  decoder.cnn_keys: 'image'
  decoder.mlp_keys: '$^'

# Tiny, for tests (deter stays 1024 as in the reference's debug preset).
debug:
  threads: 1
  precision: '32'             # the same numbers on every machine, with or without native bf16
  env: {length: 100, restart: false, amount: 2, parallel: none}
  train: {save_every: 300, video_every: 300, log_every: 300, train_fill: 100, eval_fill: 100, train_every: 30, train_steps: 1,
          log_seconds: 0, save_seconds: 0}
  batch_size: 8
  replay: {size: 500, chunk: 12}
  encoder.cnn_depth: 16
  decoder.cnn_depth: 16
  rssm: {units: 64, stoch: 8, classes: 8}
  '.*\.layers': 2
  '.*\.units': 64
  '.*\.wd': 0.0

# ---------------------------------------------------------------------------
# Suites (docs/envs.md).

pinpad:
  task: pinpad_five
  encoder: {cnn_keys: 'image', mlp_keys: '$^'}
  decoder: {cnn_keys: 'image', mlp_keys: '$^'}

loconav:
  task: loconav_ant_maze_m
  encoder: {cnn_keys: 'image', mlp_keys: '.*(joints|sensors|actuator|effectors|appendages|bodies|height|zaxis).*'}
  decoder: {cnn_keys: 'image', mlp_keys: '.*(joints|sensors|actuator|effectors|appendages|bodies|height|zaxis).*'}
  train.log_keys_max: '^log_.*'

dmc_vision:
  task: dmc_walker_walk
  encoder: {cnn_keys: 'image', mlp_keys: '$^'}
  decoder: {cnn_keys: 'image', mlp_keys: '$^'}
  env.repeat: 1

dmc_proprio:
  task: dmc_walker_walk
  encoder: {cnn_keys: '$^', mlp_keys: '.*'}
  decoder: {cnn_keys: '$^', mlp_keys: '.*'}
  env.repeat: 1

atari:
  task: atari_pong
  encoder: {cnn_keys: 'image', mlp_keys: '$^'}
  decoder: {cnn_keys: 'image', mlp_keys: '$^'}
  env: {gray: true, repeat: 4}
  train.steps: 50000000

crafter:
  task: crafter_reward
  encoder: {cnn_keys: 'image', mlp_keys: '$^'}
  decoder: {cnn_keys: 'image', mlp_keys: '$^'}
  train.log_keys_max: '^log_achievement_.*'
  train.log_keys_sum: '^log_reward$'

dmlab:
  task: dmlab_rooms_collect_good_objects_train
  encoder: {cnn_keys: 'image', mlp_keys: 'reward'}
  decoder: {cnn_keys: 'image', mlp_keys: '$^'}
  env.repeat: 4
  train.steps: 50000000

# ---------------------------------------------------------------------------
# Ablations (appendix B, C, D and A's "worker task reward").

no_goal_ae:
  goal_autoencoder: false

goal_reward_cosine_max: {goal_reward: cosine_max}
goal_reward_inner: {goal_reward: dot}
goal_reward_inner_normed: {goal_reward: normed_inner}
goal_reward_l2: {goal_reward: norm}

expl_manager: {manager_rews.expl: 0.1, worker_rews.expl: 0.0}
expl_worker: {manager_rews.expl: 0.0, worker_rews.expl: 0.1}
expl_both: {manager_rews.expl: 0.1, worker_rews.expl: 0.1}
expl_none: {manager_rews.expl: 0.0, worker_rews.expl: 0.0}

worker_task_reward: {worker_rews.extr: 1.0}
