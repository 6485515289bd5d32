"""What a new user meets first: the console script and its help, tab completion, a wheel install outside
the checkout, readable progress and summaries, MLflow names and tags, comparable recordings, the gym
env's frames, and the launchers and tracking server for more than one machine."""

import json
import logging
import os
import re
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from pipeline.progress import Progress
from pipeline.stages import STAGES
from tests.conftest import REPO, error_lines, mlflow_runs, run_cli, same_recording

BIN = Path(sys.executable).parent
EPISODE = ("stage=control", "controller=geometric", "sim.timeout_s=3")


def test_no_arguments_prints_the_stage_list_without_composing_a_config() -> None:
    probe = ("import sys; sys.argv = ['lgnmpc']; from pipeline.__main__ import main; main(); "
             "heavy = [m for m in ('torch', 'mlflow', 'pybullet', 'optuna') if m in sys.modules]; "
             "print('HEAVY', heavy)")
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert "HEAVY []" in proc.stdout  # no plugin scan (it imports optuna), no heavy import: the bench times it
    help_text = proc.stdout.split("HEAVY")[0]
    for stage in [*STAGES, "all"]:
        assert f"\n  {stage} " in help_text, stage
    assert "examples:" in help_text and "lgnmpc stage=control controller=geometric" in help_text
    # the console script and --help (Hydra's, with the custom template) print the same text
    script = subprocess.run([BIN / "lgnmpc"], capture_output=True, text=True, cwd=REPO)
    hydra_help = subprocess.run([BIN / "lgnmpc", "--help"], capture_output=True, text=True, cwd=REPO)
    assert script.returncode == hydra_help.returncode == 0
    assert script.stdout.rstrip() == hydra_help.stdout.rstrip() == help_text.rstrip()


def test_tab_completion_of_the_console_script() -> None:
    script = ('eval "$(lgnmpc -sc install=bash)"; COMP_LINE="lgnmpc controller=n"; COMP_POINT=${#COMP_LINE}; '
              'COMP_CWORD=1; hydra_bash_completion; echo "${COMPREPLY[@]}"')
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ['PATH']}"}
    proc = subprocess.run(["bash", "-c", script], capture_output=True, text=True, cwd=REPO, env=env, timeout=60)
    nmpc = ("adaptive", "fixed", "freeze_only", "oracle", "oracle_ascend", "oracle_descend", "oracle_flat")
    assert proc.stdout.split() == [f"controller=nmpc_{c}" for c in nmpc], proc.stderr


def test_pyproject_lists_every_package_of_the_tree() -> None:
    """pyproject lists its packages (the configs' mapping to pipeline/conf rules out setuptools' find): a new
    package folder missing from the list would be missing from the wheel."""
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    tree = {".".join(p.parent.relative_to(REPO).parts) for top in ("pipeline", "hydra_plugins")
            for p in (REPO / top).rglob("__init__.py")}
    assert listed == tree | {"pipeline.conf", "pipeline.conf.experiment"}


def test_the_readme_and_docs_link_only_to_pages_and_files_that_exist() -> None:
    """The README's first screen points into docs/; every relative link of it and of the pages resolves."""
    pages = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    assert len(pages) > 10
    for page in pages:
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", page.read_text()):
            if not target.startswith(("http://", "https://")):
                assert (page.parent / target).exists(), f"{page.name}: {target}"
    linked = set(re.findall(r"\]\(docs/([^)#]+)", (REPO / "README.md").read_text()))
    assert linked == {p.name for p in pages[1:]}  # every page is reachable from the README


def test_a_wheel_install_runs_a_stage_outside_the_checkout(tmp_path) -> None:
    """The wheel carries the configs (conf/, experiments/) and the launcher plugin (hydra_plugins/): installed into a
    fresh venv (dependencies from this one, the checkout not on the path), it runs a stage from another folder
    under ``hydra/launcher=local_parallel``, writing there."""
    src = tmp_path / "src"
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True,
                           text=True, check=True).stdout.split()
    for name in files:
        if (REPO / name).is_file() and not name.startswith(("tests/", "reports/", "cache/")):
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            (src / name).write_bytes((REPO / name).read_bytes())
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", wheels,
                    src], check=True, capture_output=True)
    wheel = next(wheels.glob("lgnmpc_pipeline-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv], check=True)
    site = next((venv / "lib").glob("python3*/site-packages"))
    deps = next(Path(p) for p in sys.path if p.endswith("site-packages") and (Path(p) / "torch").is_dir())
    (site / "deps.pth").write_text(f"{deps}\n")  # a plain path: the checkout's editable .pth is not read
    subprocess.run([sys.executable, "-m", "pip", "--python", venv / "bin" / "python", "install", "-q", "--no-deps",
                    wheel], check=True, capture_output=True)
    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "LGNMPC_ROOT")}
    where = subprocess.run([venv / "bin" / "python", "-c", "import pipeline; print(pipeline.__file__)"],
                           capture_output=True, text=True, cwd=work, env=env)
    assert where.stdout.strip().startswith(str(site)), where
    proc = subprocess.run([venv / "bin" / "lgnmpc", "-m", *EPISODE, "terrain=block", "hydra/launcher=local_parallel"],
                          capture_output=True, text=True, cwd=work, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = next((work / "multirun" / "control").iterdir()) / "0"  # the wheel's launcher plugin (hydra_plugins/) ran it
    assert json.loads((out / "metrics.json").read_text())["controller"] == "geometric"
    assert (out / "episode.rrd").exists() and (work / ".mlflow" / "mlflow.db").exists()


def test_a_non_tty_log_has_progress_lines_not_bar_updates(caplog) -> None:
    caplog.set_level(logging.INFO, "pipeline.progress")
    with Progress(10, "demo", "step", every_s=0.0) as bar:
        for _ in range(4):
            bar.update()
        bar.close("stopped early at 4")
    lines = [r.getMessage() for r in caplog.records]
    assert lines[:3] == ["demo: 1/10 step (10 %), 0 s", "demo: 2/10 step (20 %), 0 s", "demo: 3/10 step (30 %), 0 s"]
    assert lines[-1] == "demo: stopped early at 4 (4/10 step, 0 s)"


def test_a_multirun_names_tags_and_summarises_its_runs_and_records_comparably(tmp_path) -> None:
    """Three jobs (block twice, then flat): distinct MLflow names, plain tags with the commit, params of the
    groups the job reads only; the printed table; equal recordings for equal configs, not for others."""
    db, sweep = f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "sweep"
    proc = run_cli("-m", *EPISODE, "terrain=block,block,flat", f"hydra.sweep.dir={sweep}", mlflow_uri=db)
    assert proc.returncode == 0, proc.stderr[-2000:]
    # the printed table: the job, what varies between jobs, the headline columns first
    assert "| job | overrides | success | final_x | penalty_physical |" in proc.stdout
    assert "| 0 | terrain=block | False |" in proc.stdout and "| 2 | terrain=flat | False |" in proc.stdout
    runs = mlflow_runs(db)
    parent = next(r for r in runs if r.info.run_name.startswith("multirun/control/"))
    children = [r for r in runs if r is not parent]
    assert sorted(r.info.run_name for r in children) == ["control/geometric/block/s0-r0 #0",
                                                         "control/geometric/block/s0-r0 #1",
                                                         "control/geometric/flat/s0-r0 #2"]
    assert parent.data.tags["kind"] == "multirun" and "terrain=block,block,flat" in parent.data.tags["sweep.overrides"]
    from mlflow.tracking import MlflowClient

    experiment = MlflowClient(db).get_experiment(parent.info.experiment_id)  # a training experiment, not GenAI
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    for run in children:
        tags = run.data.tags
        assert tags["mlflow.parentRunId"] == parent.info.run_id
        assert (tags["stage"], tags["controller"]) == ("control", "geometric") and tags["terrain"] in ("block", "flat")
        assert tags["mlflow.source.git.commit"] == commit and tags["git_dirty"] in ("true", "false")
        # MLflow's UI: the source (a local run of the console script) and its entry point, the stage
        assert (tags["mlflow.source.name"], tags["mlflow.source.type"], tags["mlflow.project.entryPoint"]) == \
            ("lgnmpc", "LOCAL", "stage=control")
        groups = {k.split(".")[0] for k in run.data.params}
        assert groups <= {"sim", "robot", "terrain", "controller", "compare", "seed", "repeat", "objective"}, groups
        assert {"sim", "terrain", "controller"} <= groups
    assert same_recording(sweep / "0" / "episode.rrd", sweep / "1" / "episode.rrd")
    assert not same_recording(sweep / "0" / "episode.rrd", sweep / "2" / "episode.rrd")
    # where each job's time went: the later jobs of the one process import nothing again
    timings = [json.loads((sweep / str(i) / "timing.json").read_text()) for i in range(3)]
    assert [t["earlier_jobs"] for t in timings] == [0, 1, 2]
    assert all(t["loop"] > 0 and t["loop.controller"] + t["loop.recording"] <= t["loop"] for t in timings)
    assert timings[2]["imports"] < 0.1 * timings[0]["imports"] and "compose" not in timings[2]


def test_the_gym_env_renders_rgb_frames() -> None:
    import gymnasium as gym

    from pipeline.sim.gym_env import TrackedRobotEnv  # importing it registers the env

    env = gym.make("lgnmpc/TrackedRobot-v0", overrides=["terrain=stairs_up"], render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(15):
        env.step(np.array([1.0, 1.0], np.float32))
    later = env.render()
    env.close()
    assert first.shape == (240, 320, 3) and first.dtype == np.uint8 and first.std() > 10
    assert np.abs(later.astype(int) - first).mean() > 1  # the camera follows a moving robot
    with pytest.raises(ValueError, match="render_mode='ansi'"):
        TrackedRobotEnv(render_mode="ansi")


def test_a_bad_job_of_a_multirun_is_one_line_naming_the_job(tmp_path, mlflow_db) -> None:
    proc = run_cli("-m", *EPISODE, "seed=0,-1", f"hydra.sweep.dir={tmp_path / 'sweep'}", mlflow_uri=mlflow_db)
    assert proc.returncode == 2
    [line] = [line for line in proc.stderr.splitlines() if line.strip()]
    assert line.startswith("error: job [stage=control controller=geometric sim.timeout_s=3 seed=-1") and \
        line.endswith("seed=-1: must be ≥ 0")


def test_a_missing_launcher_plugin_names_its_extra(mlflow_db) -> None:
    proc = run_cli("-m", "stage=control", "hydra/launcher=ray_cluster", mlflow_uri=mlflow_db)
    assert proc.returncode == 2 and "pip install -e '.[ray]'" in error_lines(proc)[0]


def test_sqlite_tracking_warns_for_launchers_that_span_hosts(tmp_path, caplog) -> None:
    from hydra import compose, initialize_config_dir

    from pipeline import CONF_DIR
    from pipeline.tracking.callbacks import MlflowMultirunCallback

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        cfg = compose("config", ["stage=control", "hydra/launcher=slurm", f"hydra.sweep.dir={tmp_path / 's'}",
                                 f"tracking.mlflow.local_dir={tmp_path}"], return_hydra_config=True)
    caplog.set_level(logging.WARNING, "pipeline.tracking.callbacks")
    MlflowMultirunCallback().on_multirun_start(cfg)
    assert any("SlurmLauncher may run jobs on several hosts, and a SQLite tracking database is not safe"
               in r.getMessage() for r in caplog.records)


def test_the_submitit_launcher_runs_a_multirun_locally(tmp_path) -> None:
    """The Slurm path through submitit's local executor: the same jobs, pickled and run by submitit."""
    db = f"sqlite:///{tmp_path / 'mlflow.db'}"
    proc = run_cli("-m", *EPISODE, "terrain=block,flat", "hydra/launcher=submitit_local",
                   f"hydra.sweep.dir={tmp_path / 'sweep'}", mlflow_uri=db)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert all((tmp_path / "sweep" / str(i) / "metrics.json").exists() for i in range(2))
    assert any((tmp_path / "sweep" / ".submitit").rglob("*_log.out"))
    runs = mlflow_runs(db)
    assert len(runs) == 3 and {r.info.status for r in runs} == {"FINISHED"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def mlflow_server(tmp_path):
    """``mlflow server`` on 127.0.0.1 with a SQLite backend and an artifact root: the shared store of a
    cluster (docs/cluster.md, "Beyond one machine")."""
    import urllib.request

    port = _free_port()
    log = (tmp_path / "server.log").open("w")
    server = subprocess.Popen([BIN / "mlflow", "server", "--backend-store-uri", f"sqlite:///{tmp_path / 'server.db'}",
                               "--artifacts-destination", tmp_path / "artifacts", "--host", "127.0.0.1", "--port",
                               str(port), "--workers", "1"], stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while True:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as answer:
                if answer.status == 200:
                    break
        except OSError:
            if server.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"mlflow server did not start: {(tmp_path / 'server.log').read_text()[-2000:]}"
                                   ) from None
            time.sleep(0.5)
    yield url, tmp_path / "artifacts"
    server.terminate()
    server.wait(30)


@pytest.mark.long(seconds=50)
def test_two_parallel_workers_log_to_an_mlflow_server(tmp_path, mlflow_server) -> None:
    url, artifacts = mlflow_server
    proc = run_cli("-m", *EPISODE, "terrain=block,flat", "hydra/launcher=local_parallel",
                   f"hydra.sweep.dir={tmp_path / 'sweep'}", mlflow_uri=url)
    assert proc.returncode == 0, proc.stderr[-2000:]
    runs = {r.info.run_name: r for r in mlflow_runs(url)}
    children = [r for name, r in runs.items() if name.startswith("control/geometric/")]
    assert len(children) == 2 and {r.info.status for r in runs.values()} == {"FINISHED"}
    for run in children:  # the artifacts went through the server into its artifact root
        assert list(artifacts.rglob(f"{run.info.run_id}/artifacts/metrics.json"))
        assert list(artifacts.rglob(f"{run.info.run_id}/artifacts/rerun/episode.rrd"))


CHROMIUM = Path("/usr/bin/chromium")


@pytest.mark.slow
def test_the_mlflow_ui_shows_training_runs_with_their_source_and_distinct_names(tmp_path, mlflow_server) -> None:
    """MLflow's own UI in headless Chromium (``make screenshots``: Debian's chromium and the ``ui`` extra): the
    same command run twice gives two runs of distinct names; the page the job's summary prints opens in the
    model-training view (runs, not GenAI evaluations) and shows the source, the console script at its commit.
    The screenshots go to ``$LGNMPC_SCREENSHOTS`` (``docs/`` for the committed ones)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("needs the ui extra: pip install -e '.[ui]' (or make screenshots)", pytrace=False)
    if not CHROMIUM.exists():
        pytest.fail(f"needs Debian's chromium at {CHROMIUM} (apt-get install chromium)", pytrace=False)
    url, _ = mlflow_server
    pages = []
    for i in range(2):
        proc = run_cli(*EPISODE, "terrain=block", mlflow_uri=url, out_dir=tmp_path / f"run{i}")
        assert proc.returncode == 0, proc.stderr[-2000:]
        pages += re.findall(r"http://\S+\?workflowType=machine_learning", proc.stdout)  # the summary's link
    runs = {r.info.run_id: r for r in mlflow_runs(url)}
    names = [r.info.run_name for r in runs.values()]
    assert len(pages) == 2 and len(set(names)) == 2
    assert all(n.startswith("control/geometric/block/s0-r0 @") for n in names)
    shots = Path(os.environ.get("LGNMPC_SCREENSHOTS", tmp_path))
    commit = subprocess.run(["git", "rev-parse", "--short=7", "HEAD"], cwd=REPO, capture_output=True, text=True)
    flags = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
             "--disable-component-update", "--disable-sync"]  # no connection beyond 127.0.0.1
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=flags)
        view = browser.new_page(viewport={"width": 1400, "height": 900})
        view.goto(pages[0])
        view.get_by_text("About this run").wait_for(timeout=60_000)
        body = view.inner_text("body")
        run = runs[pages[0].split("/runs/")[1].split("?")[0]]
        assert run.info.run_name in body and "Model training" in body and "Evaluation runs" not in body
        source = view.get_by_text("Source", exact=True).locator("xpath=..").inner_text()
        assert "lgnmpc" in source and commit.stdout.strip()[:7] in source, source
        if view.get_by_role("button", name="Close").count():  # MLflow's assistant opens on a first visit
            view.get_by_role("button", name="Close").first.click()
        view.screenshot(path=str(shots / "mlflow_run.png"))
        view.goto(pages[0].split("/runs/")[0] + "?workflowType=machine_learning")
        for name in names:
            view.get_by_text(name).first.wait_for(timeout=60_000)
        view.screenshot(path=str(shots / "mlflow_runs.png"))
        browser.close()


@pytest.mark.slow
def test_the_ray_launcher_against_a_local_head(tmp_path) -> None:
    """Opt-in (``pip install -e '.[ray]'``): a Ray head on 127.0.0.1, then ``hydra/launcher=ray_cluster``.
    Ray 2.5x wants an authentication token on every node: one is generated in a home of the test's own."""
    pytest.importorskip("ray")
    env = {"HOME": str(tmp_path / "home"), "RAY_ADDRESS": "", "RAY_USAGE_STATS_ENABLED": "0"}
    ray = [BIN / "ray"]
    assert subprocess.run([*ray, "get-auth-token", "--generate"], capture_output=True, env={**os.environ, **env},
                          timeout=120).returncode == 0
    head = subprocess.run([*ray, "start", "--head", "--node-ip-address", "127.0.0.1", "--num-cpus", "2",
                           "--disable-usage-stats"], capture_output=True, text=True, env={**os.environ, **env},
                          timeout=180)
    assert head.returncode == 0, head.stderr[-2000:]
    try:
        db = f"sqlite:///{tmp_path / 'mlflow.db'}"
        proc = run_cli("-m", *EPISODE, "terrain=block,flat", "hydra/launcher=ray_cluster",
                       f"hydra.sweep.dir={tmp_path / 'sweep'}", mlflow_uri=db, timeout=600, env=env)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert all((tmp_path / "sweep" / str(i) / "metrics.json").exists() for i in range(2))
        assert {r.info.status for r in mlflow_runs(db)} == {"FINISHED"} and len(mlflow_runs(db)) == 3
    finally:
        subprocess.run([*ray, "stop", "--force"], capture_output=True, env={**os.environ, **env}, timeout=120)


@pytest.mark.slow
def test_bench_episode_splits_a_single_run_and_a_parallel_multirun(tmp_path, mlflow_db) -> None:
    """~45 s of five jobs (`make test-slow`): each job's timing.json accounts for the process's wall time, the
    loop's parts lie within the loop; the bench reads a single run and a 2-worker multirun (3 jobs: one
    worker runs two, the second of which starts warm) and writes its table."""
    proc = run_cli("stage=bench", "bench=episode", "bench.controller=geometric", "bench.terrain=flat",
                   "bench.multirun_jobs=3", "bench.overrides=['sim.timeout_s=2']", mlflow_uri=mlflow_db,
                   out_dir=tmp_path / "bench")
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = json.loads((tmp_path / "bench" / "metrics.json").read_text())
    assert m["multirun_jobs"] == 3 and m["multirun_later_jobs"] >= 1
    top = ("before_job", "compose", "imports", "tracking", "build", "loop", "artifacts", "finish")
    single = sum(m[f"wall_single_{k}"] for k in top)
    assert 0.6 * m["wall_single_process_s"] <= single <= m["wall_single_process_s"]
    for run in ("single", "multirun"):
        loop = m[f"wall_{run}_loop"]
        assert loop > 0 and m[f"wall_{run}_loop_controller"] + m[f"wall_{run}_loop_recording"] <= loop
        assert m[f"wall_{run}_overhead"] == pytest.approx(m[f"wall_{run}_total"] - loop)
    assert m["wall_multirun_imports"] < m["wall_single_imports"]  # a warm worker imports nothing again
    jobs = [json.loads(p.read_text()) for p in (tmp_path / "bench" / "multirun").glob("*/timing.json")]
    assert sorted(j["earlier_jobs"] for j in jobs)[:2] == [0, 0] and len(jobs) == 3
    assert "overhead / loop" in (tmp_path / "bench" / "table.txt").read_text()


@pytest.mark.long(seconds=25)
def test_a_multirun_on_empty_stores_builds_the_dataset_and_the_model_once(tmp_path) -> None:
    """The first command of a fresh checkout: a geometric and an NMPC controller, two repeats each, on 2 workers
    with nothing built. Whichever NMPC job takes the lock first builds the dataset and then the model (one
    line each, saying so); the other waits and finds them. Every job finishes."""
    root = tmp_path / "root"
    proc = run_cli("-m", "stage=control", "controller=geometric,nmpc_fixed", "terrain=block", "repeat=0,1",
                   "+experiment=smoke", "sim.timeout_s=3", "data.samples=400", "data.max_episode_s=3",
                   "model.train.max_epochs=40",
                   "hydra/launcher=local_parallel", f"hydra.sweep.dir={tmp_path / 'sweep'}",
                   mlflow_uri=f"sqlite:///{tmp_path / 'm.db'}", env={"LGNMPC_ROOT": str(root)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(list((root / ".datasets").glob("*.npz"))) == 1
    assert len([d for d in (root / ".models").iterdir() if (d / "weights.npz").exists()]) == 1
    built = [r.info.run_name for r in mlflow_runs(f"sqlite:///{tmp_path / 'm.db'}")
             if r.info.run_name in ("control/datagen", "control/train")]
    assert sorted(built) == ["control/datagen", "control/train"]
    logs = "".join(p.read_text() for p in (tmp_path / "sweep").glob("*/*.log"))
    assert logs.count("needs the dataset (not in") == 1 and logs.count("needs the model (not in") == 1
    assert len(list((tmp_path / "sweep").glob("*/metrics.json"))) == 4
