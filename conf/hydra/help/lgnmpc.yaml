# `lgnmpc --help` (and `lgnmpc` with no arguments, printed without composing: pipeline.__main__.short_help):
# what a new user needs first. `--hydra-help` is Hydra's own.
app_name: lgnmpc
header: |
  lgnmpc — offline reproduction of "Language-Guided Terrain-Adaptive Neural MPC" (one Hydra job = one stage)

  usage: lgnmpc stage=<name> [key=value ...]      (also: python -m pipeline ...)
         lgnmpc -m stage=<name> key=a,b ...         a multirun sweep, one job per combination
footer: |
  stages (stage=…):
    control     one closed-loop episode: controller=geometric|nmpc_fixed|nmpc_adaptive|ppo, terrain=…
    datagen     simulated driving data for the neural kinematics model (Sec. IV-A)
    train       fit the terrain-conditioned kinematics model with the control-aware loss (eq. 9–12)
    ablation    the loss ablation, Types 1–3 (Table I, Figs. 4–5)
    train_ppo   the PPO baseline's policy
    train_llm   SmolLM2 fine-tuned for the choices task (llm=smollm2_ft)
    generalize  the multi-height course (Fig. 7)
    compare     Table II from a control multirun (+experiment=compare)
    preferences an operator preference's contrasts per answerer (+experiment=preferences)
    imu         real-log IMU analysis (pitch, vibration)
    report      reports/: Markdown, HTML, figures, comparison.json and the ledger runs.csv
    verify      re-run the ledger's rows offline; exit 2 unless every number is identical
    bench       a benchmark (bench=startup|nmpc|sim|train|datagen|imu|cache|llm|llm_eval|episode): table + metrics.json
    all         datagen → train → ablation → train_ppo → generalize → imu (make run adds the rest)

  examples:
    lgnmpc stage=control controller=geometric terrain=stairs_up     # one episode, ~10 s, no model needed
    lgnmpc stage=control +experiment=smoke                           # any stage at CI scale
    lgnmpc -m stage=control controller=geometric terrain=block,stairs_up,stairs_down seed=0,1,2

  outputs: outputs/<stage>/<time>/ (a multirun: multirun/<stage>/<time>/<job>/): metrics.json, <stage>.log,
           episode.rrd (open: rerun <file>); tracking: MLflow in .mlflow/mlflow.db
           (open: mlflow ui --backend-store-uri sqlite:///.mlflow/mlflow.db); roots: $$LGNMPC_ROOT or here.
  more: lgnmpc stage=control --cfg job   prints the composed config;  --hydra-help: Hydra's own help
        tab completion: eval "$$(lgnmpc -sc install=bash)"
  config groups (group: options):
  $APP_CONFIG_GROUPS
template: |
  ${hydra.help.header}
  ${hydra.help.footer}
