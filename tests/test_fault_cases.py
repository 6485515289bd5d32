"""Faults found by trying the tool as a user would (round two): the wall clock never steers a
reproducible trajectory, policy files run no code, a new MLflow database survives concurrent first
use, an empty store deletes nothing committed, and bad input of every kind is one line."""

import base64
import csv
import json
import os
import pickle
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from pipeline.adapt.cache import LlmCache, make_entry
from pipeline.adapt.clients import complete
from pipeline.adapt.completion import Completion, LlmError, LlmRequest
from pipeline.adapt.regulator import make_client
from pipeline.errors import InputError
from tests.conftest import REPO, error_lines, mlflow_runs, run_cli
from tests.fake_llm import FakeLlm

STALL = REPO / "tests" / "stall"


# ---------------------------------------------------------------- case 0: no wall clock in a trajectory
def _stalled_run(tmp_path: Path, name: str, weights: Path, cache: Path, mlflow_db: str, *extra: str,
                 stall: bool) -> tuple[dict, list[str]]:
    env = {"PYTHONPATH": os.pathsep.join(filter(None, [str(STALL), os.environ.get("PYTHONPATH", "")])),
           "STALL_EVERY": "7", "STALL_MS": "80"} if stall else None
    out = tmp_path / name
    proc = run_cli("stage=control", "controller=nmpc_adaptive", "terrain=block",
                   "sim.timeout_s=12", f"model.weights={weights}", f"llm.cache.dir={cache}", *extra,
                   mlflow_uri=mlflow_db, out_dir=out, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    keys = [json.loads(line)["key"] for line in (out / "adaptation.jsonl").read_text().splitlines()]
    return metrics, keys


def test_an_80_ms_stall_in_some_solves_changes_no_metric_and_no_cache_key(tmp_path, trained_weights,
                                                                            mlflow_db) -> None:
    """The same adaptive episode on a quiet and on a stalled machine (every 7th solve 80 ms late, past
    the 50 ms deadline): identical deterministic metrics and keys; in real-time mode the stall acts."""
    cache = tmp_path / "cache"
    quiet, quiet_keys = _stalled_run(tmp_path, "quiet", trained_weights, cache, mlflow_db,
                                     "llm.cache.mode=record", stall=False)
    stalled, stalled_keys = _stalled_run(tmp_path, "stalled", trained_weights, cache, mlflow_db,
                                         "llm.cache.mode=replay", stall=True)
    assert stalled["wall_deadline_overruns"] >= 3 and quiet["solver_failures"] == stalled["solver_failures"] == 0
    deterministic = lambda m: {k: v for k, v in m.items() if not k.startswith("wall_")}  # noqa: E731
    assert deterministic(quiet) == deterministic(stalled) and quiet_keys == stalled_keys
    realtime, _ = _stalled_run(tmp_path, "realtime", trained_weights, cache, mlflow_db, "llm.cache.mode=record",
                               "controller.solver.realtime=true", stall=True)
    assert realtime["realtime"] is True and realtime["solver_failures"] >= 3  # each late solve fell back
    assert any(realtime[k] != v for k, v in deterministic(quiet).items() if k != "solver_failures")


# ------------------------------------------------------------------- case 1: no code run from a policy file
class _Payload:
    """Unpickling this writes ``marker``: what a hostile ppo.zip's SB3 ``data`` could do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').write('ran')",)


def _evil_zip(tmp_path: Path) -> tuple[Path, Path]:
    marker, path = tmp_path / "payload_ran", tmp_path / "evil.zip"
    blob = base64.b64encode(pickle.dumps(_Payload(marker))).decode()
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", json.dumps({"lr_schedule": {":type:": "<class 'function'>", ":serialized:": blob}}))
    return path, marker


def test_a_policy_file_outside_the_store_runs_no_code_unless_trusted(tmp_path, mlflow_db) -> None:
    evil, marker = _evil_zip(tmp_path)
    proc = run_cli("stage=control", "controller=ppo", f"controller.checkpoint={evil}", "terrain=flat",
                   mlflow_uri=mlflow_db, out_dir=tmp_path / "run")
    assert proc.returncode == 2 and not marker.exists()
    assert len(error_lines(proc)) == 1 and "controller.trust_checkpoint=true" in error_lines(proc)[0]
    # the payload is real: trusting the file runs it (and the file is then no readable policy)
    proc = run_cli("stage=control", "controller=ppo", f"controller.checkpoint={evil}", "terrain=flat",
                   "controller.trust_checkpoint=true", mlflow_uri=mlflow_db, out_dir=tmp_path / "trusted")
    assert proc.returncode == 2 and marker.exists() and "not a readable PPO policy" in proc.stderr


def _ledger(path: Path, overrides: dict, **columns: str) -> Path:
    from pipeline.results import LEDGER_COLUMNS

    row = {"section": "comparison", "terrain": "flat", "controller": "geometric", "llm": "rules", "llm_model": "",
           "repeat": "0", "seed": "0", "overrides": json.dumps(overrides), "llm_keys": "", **columns}
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*LEDGER_COLUMNS, *[c for c in row if c not in LEDGER_COLUMNS]])
        writer.writeheader()
        writer.writerow(row)
    return path


def test_verify_vets_a_rows_overrides_before_running_it(tmp_path, mlflow_db) -> None:
    """A ledger row naming a hostile checkpoint (as ``controller=ppo``), one granting itself trust, one
    with a control_dt of 0 (which looped at t = 0 for 400 s): each one line naming the row, nothing run."""
    evil, marker = _evil_zip(tmp_path)
    cases = [({"controller.checkpoint": str(evil)}, {"controller": "ppo"}, "trust_checkpoint=true"),
             ({"controller.checkpoint": str(evil), "controller.trust_checkpoint": "true"}, {"controller": "ppo"},
              "only a user may set"),
             ({"sim.control_dt": "0"}, {}, "sim.control_dt=0: must be > 0")]
    for i, (overrides, columns, says) in enumerate(cases):
        ledger = _ledger(tmp_path / f"ledger{i}.csv", overrides, **columns)
        proc = run_cli("stage=verify", f"verify.ledger={ledger}", mlflow_uri=mlflow_db, out_dir=tmp_path / f"v{i}",
                       timeout=120)
        assert proc.returncode == 2 and not marker.exists(), proc.stderr[-2000:]
        assert len(error_lines(proc)) == 1 and "ledger row 1" in error_lines(proc)[0] and says in proc.stderr


# ------------------------------------------------------ case 2: concurrent first use of an MLflow database
def test_concurrent_first_runs_on_a_new_database_all_finish(tmp_path) -> None:
    """Three single runs started together on a database that does not exist yet: each creates or
    migrates the schema under the lock, all three finish, and the database serves a fourth."""
    db = f"sqlite:///{tmp_path / 'new' / 'mlflow.db'}"
    args = [sys.executable, "-m", "pipeline", "stage=control", "controller=geometric", "terrain=flat",
            "sim.timeout_s=0.5", f"tracking.mlflow.uri={db}"]
    procs = [subprocess.Popen([*args, f"hydra.run.dir={tmp_path / str(i)}"], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(3)]
    outcomes = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    assert all(code == 0 for code, _ in outcomes), [err[-500:] for _, err in outcomes]
    assert sorted(r.info.status for r in mlflow_runs(db)) == ["FINISHED"] * 3


# --------------------------------------------------------- case 3: an empty store deletes nothing committed
def test_a_report_from_an_empty_store_refuses_and_deletes_nothing(tmp_path) -> None:
    reports, records = tmp_path / "reports", tmp_path / "cache" / "llm"
    shutil.copytree(REPO / "reports", reports)
    shutil.copytree(REPO / "cache" / "llm", records)
    before = {p: p.read_bytes() for p in [*reports.rglob("*"), *records.rglob("*")] if p.is_file()}
    proc = run_cli("stage=report", f"report.dir={reports}", f"report.llm_records={records}",
                   mlflow_uri=f"sqlite:///{tmp_path / 'empty.db'}", out_dir=tmp_path / "run", timeout=300)
    assert proc.returncode == 2 and len(error_lines(proc)) == 1, proc.stderr[-2000:]
    assert "comparison 210 → 0" in error_lines(proc)[0] and "report.force=true" in error_lines(proc)[0]
    after = {p: p.read_bytes() for p in [*reports.rglob("*"), *records.rglob("*")] if p.is_file()}
    assert after == before


def test_a_prune_the_ledger_cannot_explain_is_refused(tmp_path) -> None:
    records = tmp_path / "llm"
    shutil.copytree(REPO / "cache" / "llm", records)
    count = len(list(records.glob("*.json")))
    unrelated = _ledger(tmp_path / "unrelated.csv", {}, llm_keys="f" * 64)
    empty = _ledger(tmp_path / "empty.csv", {})
    for ledger, says in ((unrelated, "key(s) that"), (empty, "name no key")):
        proc = subprocess.run([sys.executable, "-m", "pipeline.adapt.cache", "--dir", str(tmp_path), "prune",
                               "--keep", str(ledger)], capture_output=True, text=True, cwd=REPO)
        assert proc.returncode == 2 and says in proc.stderr and len(list(records.glob("*.json"))) == count
    proc = subprocess.run([sys.executable, "-m", "pipeline.adapt.cache", "--dir", str(tmp_path), "prune",
                           "--keep", str(empty), "--force"], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0 and not list(records.glob("*.json"))


# ------------------------------------------------------------ cases 6, 7, 9 and the 429: hostile answers
@pytest.fixture(params=["dashscope", "openai"])
def provider(request, monkeypatch) -> str:
    from tests.test_llm import KEY

    monkeypatch.setenv("TEST_LLM_KEY", KEY)
    return request.param


@pytest.mark.parametrize(("content", "stored"), [(f'{{"v_ref": {"9" * 400}}}', True), ("[" * 100000, False),
                                               ("{" * 100000, False), ('{"v_ref": 0.2} ' + "x" * 70000, False)])
def test_an_unusable_answer_keeps_lambda_and_replays_without_a_crash(tmp_path, provider, content, stored) -> None:
    """A 400-digit number (a JSON object, so stored like any answer with a bad value: dropped by the gate),
    nesting past the parser's depth, an answer past 64 KB (neither stored): λ kept, the cache opens
    again, and a replay gives the same pass (a crash, cached first, broke every replay)."""
    from tests.test_llm import PAPER, _update, llm_config, regulate, url_of

    with FakeLlm() as fake:
        new, record = _update(fake, provider, tmp_path, content)
        replay_cfg = llm_config(provider, url_of(fake, provider), tmp_path, mode="replay")
    assert new == PAPER and (record.error or record.dropped)
    with LlmCache(tmp_path, "record") as cache:
        assert bool(cache.stored_keys()) == stored
    if stored:
        again, replayed = regulate(replay_cfg)
        assert again == PAPER and replayed.cached and replayed.dropped == record.dropped


@pytest.mark.parametrize("body", [
    {"choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": {"v_ref": 0.2}}}]},
    {"choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": '{"v_ref": 0.2}'}}],
     "usage": {"prompt_tokens": float("nan"), "completion_tokens": 3, "total_tokens": 3}}])
def test_odd_bodies_are_an_unusable_answer_or_clean_counts(tmp_path, body, monkeypatch) -> None:
    """Content that is a JSON object: unusable, λ kept. NaN token counts: dropped, the answer stored."""
    from tests.test_llm import PAPER, llm_config, regulate

    monkeypatch.setenv("TEST_LLM_KEY", "sk-fake-test-0123456789abcdef")
    doc = {"id": "x", "object": "chat.completion", "created": 0, "model": "m", **body}
    with FakeLlm(default=("raw", json.dumps(doc))) as fake:
        reg_new, record = regulate(llm_config("openai", fake.openai_url, tmp_path))
    with LlmCache(tmp_path, "record") as cache:
        stored = [cache.get(k) for k in cache.stored_keys()]
    if isinstance(body["choices"][0]["message"]["content"], dict):
        assert reg_new == PAPER and "not text" in record.error and not stored
    else:
        assert record.error is None and stored[0]["response"]["usage"] == {"completion_tokens": 3, "total_tokens": 3}


@pytest.mark.serial  # a wall-clock bound: no other test's load beside it
def test_a_trickling_server_is_cut_off_at_the_deadline(tmp_path, provider) -> None:
    """1 byte/s against timeout_s 1 and deadline_s 3: the call gives up within the deadline (it stalled
    for 170 s against 20 s and 45 s)."""
    import time

    from tests.test_llm import llm_config, request, url_of

    with FakeLlm(default=("trickle", 1.0, '{"v_ref": 0.2}')) as fake:
        llm = llm_config(provider, url_of(fake, provider), tmp_path, timeout_s=1.0, deadline_s=3.0)
        t0 = time.monotonic()
        with pytest.raises(LlmError, match=r"no whole answer|deadline|no answer"):
            complete(make_client(llm), request(provider=provider), llm)
    assert time.monotonic() - t0 < 5.0


def test_retry_after_is_waited_for(tmp_path, monkeypatch) -> None:
    import time

    from tests.test_llm import llm_config, request

    monkeypatch.setenv("TEST_LLM_KEY", "sk-fake-test-0123456789abcdef")
    with FakeLlm() as fake:
        fake.script = [("status", 429, "rate_limited", "slow down", 1.5)]
        llm = llm_config("openai", fake.openai_url, tmp_path)
        t0 = time.monotonic()
        assert complete(make_client(llm), request(provider="openai"), llm).text == '{"v_ref": 0.2}'
    assert time.monotonic() - t0 >= 1.5 and len(fake.requests) == 2


def test_an_echoed_key_goes_nowhere(tmp_path, provider, monkeypatch) -> None:
    """A server quoting the Authorization header back: the answer is refused by the key's value (not by
    its shape: this key has no sk- prefix), nothing is cached, the error does not hold it, and an
    entry that holds it anyway is never exported."""
    from tests.test_llm import PAPER, _update

    secret = "plain-key-without-a-prefix-5f2e9a"
    monkeypatch.setenv("TEST_LLM_KEY", secret)
    with FakeLlm() as fake:
        fake.script = [("echo",)]  # before _update's default
        new, record = _update(fake, provider, tmp_path, "unused")
    assert new == PAPER and "TEST_LLM_KEY" in record.error and secret not in json.dumps(record.as_dict())
    with LlmCache(tmp_path, "record") as cache:
        assert cache.stored_keys() == []
        entry = make_entry(request_of("hi"), Completion(f"{{}} {secret}", "m", "stop", {}, 0.1, "sdk"))
        cache.db.set(entry["key"], json.dumps(entry))
        with pytest.raises(InputError, match=r"not exported: the value of \$TEST_LLM_KEY"):
            cache.export(into=tmp_path / "out")
    assert not list((tmp_path / "out").glob("*.json"))


def request_of(text: str) -> LlmRequest:
    return LlmRequest("openai", "m", "v", [{"role": "user", "content": text}], {})


# ----------------------------------------------------------------- case 4, 5 and the low config cases
@pytest.mark.parametrize(("override", "message"), [
    ("sim.physics_hz=0", "sim.physics_hz=0: must be > 0"), ("sim.physics_hz=-100", "sim.physics_hz=-100: must be > 0"),
    ("sim.lidar.rays_per_fan=0", "sim.lidar.rays_per_fan=0: must be ≥ 1"),
    ("controller=nmpc_fixed controller.horizon=10000", "controller.horizon=10000: must be in [1, 200]"),
    ("terrain.goal_x=nan", "terrain.goal_x=nan: expected a finite number"),
    ("verify.limit=-1", "verify.limit=-1: must be ≥ 1 (null: every row)"),
    ("verify.limit=abc", "verify.limit='abc': expected an integer"),
    ("verify.row_timeout_s=0", "verify.row_timeout_s=0: must be > 0"),
])
def test_a_bad_value_is_named_by_the_config_checks(override, message) -> None:
    from pipeline.errors import ConfigError
    from pipeline.stages import check_job
    from tests.test_sim import config

    with pytest.raises(ConfigError) as err:
        check_job(config(*override.split()))
    assert str(err.value) == message


def test_verify_limit_minus_one_is_refused_through_the_cli(tmp_path, mlflow_db) -> None:
    """It silently skipped the last row and exited 0."""
    proc = run_cli("stage=verify", "verify.limit=-1", mlflow_uri=mlflow_db, out_dir=tmp_path / "v")
    assert proc.returncode == 2 and error_lines(proc) == ["error: verify.limit=-1: must be ≥ 1 (null: every row)"]


def test_a_row_past_its_wall_limit_is_timed_out_and_the_rows_before_it_are_kept(tmp_path, mlflow_db) -> None:
    """Row 1 finishes (and differs: its ledger metric is made up); row 2 would drive for 300 s and is cut
    at verify.row_timeout_s; verify.csv holds both, and the job fails naming them."""
    ledger = _ledger(tmp_path / "ledger.csv", {"sim.timeout_s": "0.3"}, success="made-up")
    rows = ledger.read_text().splitlines()
    slow = rows[1].replace('""sim.timeout_s"": ""0.3""', '""sim.timeout_s"": ""300"", ""terrain.goal_x"": ""100""')
    ledger.write_text("\n".join([*rows, slow]) + "\n")
    proc = run_cli("stage=verify", f"verify.ledger={ledger}", "verify.row_timeout_s=4", mlflow_uri=mlflow_db,
                   out_dir=tmp_path / "v", timeout=300)
    assert proc.returncode == 2 and "1 ran out of time" in error_lines(proc)[0], proc.stderr[-2000:]
    with (tmp_path / "v" / "verify.csv").open() as f:
        statuses = [r["status"] for r in csv.DictReader(f)]
    assert statuses == ["differs", "timed out"]


# -------------------------------------------------------------------------------- the ledger's files
def test_a_ledger_is_read_no_further_than_the_rows_taken(tmp_path) -> None:
    """A 100k-row ledger with limit=1: the first row, without reading the rest (it took 0.93 GB)."""
    import tracemalloc

    from omegaconf import OmegaConf

    from pipeline.results import iter_ledger
    from pipeline.stages.verify import selected

    ledger = _ledger(tmp_path / "big.csv", {})
    row = ledger.read_text().splitlines()[1]
    with ledger.open("a") as f:
        f.write((row + "\n") * 100_000)
    tracemalloc.start()
    picked = selected(iter_ledger(ledger), OmegaConf.create({"section": None, "controller": None, "limit": 1}))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert [n for n, _ in picked] == [1] and peak < 5e6


@pytest.mark.parametrize(("content", "says"), [
    (None, "line 2: field larger than field limit"),
    (b"\x89PNG\r\n\x1a\n\xff\xfe\x00" * 50, "not text (a binary file?)"),
])
def test_an_unreadable_ledger_is_one_error_naming_file_and_line(tmp_path, content, says) -> None:
    from pipeline.errors import PipelineError
    from pipeline.results import read_ledger

    path = tmp_path / "ledger.csv"
    if content is None:
        _ledger(path, {}, llm_keys="k" * 200_000)
    else:
        path.write_bytes(content)
    with pytest.raises(PipelineError) as err:
        read_ledger(path)
    assert str(path) in str(err.value) and says in str(err.value)


@pytest.mark.parametrize(("row", "says"), [
    ({"overrides": "not json"}, "ledger row 7: its overrides cell is not a JSON object"),
    ({"overrides": "[1, 2]"}, "ledger row 7: its overrides cell is not a JSON object"),
    ({"section": "bogus" * 600}, "ledger row 7: section 'bogusbogusbogus"),
])
def test_a_bad_ledger_row_names_the_row_and_not_its_whole_text(row, says) -> None:
    from pipeline.errors import InputError
    from pipeline.tracking.ledger import rerun_overrides

    base = {"section": "comparison", "terrain": "flat", "controller": "geometric", "llm": "rules", "seed": "0",
            "repeat": "0", "overrides": "{}"}
    with pytest.raises(InputError) as err:
        rerun_overrides(base | row, 7)
    assert str(err.value).startswith(says) and len(str(err.value)) < 300


# ------------------------------------------------------------------------- case 10 and the IMU's CSVs
@pytest.fixture(scope="module")
def imu_opts():
    from hydra import compose, initialize_config_dir

    from pipeline import CONF_DIR

    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        return compose("config").imu


@pytest.mark.serial  # a wall-clock and a memory bound: no other test's load beside it
def test_a_sparse_gigabyte_log_is_refused_before_reading(tmp_path, imu_opts) -> None:
    """1 GB of holes (it took 109 s and 10.5 GB before a MemoryError): one line, at once."""
    import time
    import tracemalloc

    from omegaconf import OmegaConf

    from pipeline.imu.readers import read_log

    path = tmp_path / "imu.csv"
    with path.open("wb") as f:
        f.truncate(2**30)
    tracemalloc.start()
    t0 = time.monotonic()
    with pytest.raises(InputError, match=r"holds no data where it starts \(NUL bytes"):
        read_log(path, "auto", imu_opts)
    assert time.monotonic() - t0 < 2 and tracemalloc.get_traced_memory()[1] < 5e6
    tracemalloc.stop()
    small = OmegaConf.merge(imu_opts, {"max_log_mb": 512})
    with path.open("wb") as f:
        f.truncate(600 * 2**20)
    with pytest.raises(InputError, match=r"is 600 MB, more than imu.max_log_mb=512"):
        read_log(path, "auto", small)


def test_a_binary_csv_says_so(tmp_path, imu_opts) -> None:
    from pipeline.imu.readers import read_log

    path = tmp_path / "imu.csv"
    path.write_bytes(b"time,ax,ay,az,wx,wy,wz\n" + b"\x00\x01\x02" * 1000)
    with pytest.raises(InputError, match="NUL bytes in its first 64 KB: a binary file"):
        read_log(path, "auto", imu_opts)


@pytest.mark.parametrize(("sep", "decimal"), [(";", ","), ("\t", ".")])
def test_a_semicolon_or_tab_csv_reads_as_the_comma_one(tmp_path, imu_opts, sep, decimal) -> None:
    """A real log written as a spreadsheet in a decimal-comma locale would (or with tabs) gives the same
    samples; it suggested imu.columns.ax."""
    import numpy as np
    import pandas as pd

    from pipeline.imu.readers import read_log
    from tests.conftest import imu_logs

    original = imu_logs() / "borealtc" / "SNOW" / "imu_20.csv"
    pd.read_csv(original).to_csv(tmp_path / "local.csv", sep=sep, decimal=decimal, index=False)
    a, b = read_log(original, "auto", imu_opts), read_log(tmp_path / "local.csv", "auto", imu_opts)
    assert np.allclose(a.accel, b.accel, rtol=1e-12) and np.allclose(a.t, b.t, rtol=1e-12)


# ---------------------------------------------------------------- case 8: a failed regulator is marked
def test_a_refused_key_marks_the_episode_degraded(tmp_path, trained_weights, mlflow_db) -> None:
    """A 401 on every call: the episode still ends FINISHED (λ_0 held), but its metrics, and so its
    ledger row, say adapt_degraded, and the MLflow run is tagged."""
    with FakeLlm(default=("status", 401, "InvalidApiKey", "bad key")) as fake:
        out = tmp_path / "run"
        proc = run_cli("stage=control", "controller=nmpc_adaptive", "terrain=block", "llm=qwen_plus",
                       f"llm.base_url={fake.dashscope_url}", "llm.cache.mode=record", f"llm.cache.dir={tmp_path}",
                       f"model.weights={trained_weights}", "sim.timeout_s=0.3", mlflow_uri=mlflow_db, out_dir=out,
                       env={"DASHSCOPE_API_KEY": "sk-fake-test-0123456789abcdef"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["adapt_errors"] == 1 and metrics["adapt_degraded"] is True
    [run] = [r for r in mlflow_runs(mlflow_db) if r.data.tags.get("hydra.output_dir") == str(out)]
    assert run.data.tags["adapt_degraded"] == "true"


def test_the_comparison_leaves_a_degraded_episode_out_and_names_it(tmp_path) -> None:
    import pandas as pd

    from pipeline.metrics.comparison import write_comparison
    from pipeline.metrics.penalties import INDICATORS
    from tests.test_compare import _paired

    runs = _paired(0.9, 6).replace({"method": {"a": "nmpc_fixed", "b": "geometric"}})
    runs["adapt_errors"] = 0
    runs.loc[(runs.terrain == "t1") & (runs.repeat == 2) & (runs.method == "geometric"), "adapt_errors"] = 1
    runs["job"], runs["job_dir"] = range(len(runs)), str(tmp_path)  # no adaptive episode: no events to read
    compare = {"scales": dict.fromkeys(INDICATORS, 2.0), "paper_methods": ["nmpc_fixed", "geometric"],
               "bootstrap": {"resamples": 200}, "event_window_s": 1.0}
    summary, _ = write_comparison(runs, compare, 0, tmp_path)
    assert summary["excluded_degraded"] == [{"terrain": "t1", "method": "geometric", "repeat": 2, "job": "5",
                                             "adapt_errors": 1}]
    repeats = {t: summary["terrains"][t]["geometric"]["repeats"] for t in ("t1", "t2")}
    kept = pd.read_csv(tmp_path / "runs.csv").query("terrain == 't1' and method == 'geometric'")
    assert repeats == {"t1": 5, "t2": 6} and 2 not in set(kept.repeat)


# ----------------------------------------------------------------------- the cache's remedies and scale
_OPEN = ("import sys; from pathlib import Path; from pipeline.adapt.cache import LlmCache\n"
         "try:\n    LlmCache(Path(sys.argv[1]), 'replay', Path(sys.argv[2])).close()\n"
         "except Exception as exc:\n    print(exc); sys.exit(2)\n")


@pytest.mark.parametrize(("mount", "says"), [
    ('mount --bind "$1" "$1" && mount -o remount,ro,bind "$1"', "is read-only"),
    ('mount -t tmpfs -o size=128k tmpfs "$1"', "is full"),
])
def test_a_read_only_or_full_cache_store_names_the_remedy_that_fits(tmp_path, mount, says) -> None:
    """Both said "delete the folder", which helps neither (root ignores permission bits, so the store is
    made read-only by a mount, in a namespace of its own, as the full disk is)."""
    store = tmp_path / "cache"
    store.mkdir()
    if "ro" in mount:  # an existing store: the first write is refused
        from pipeline.adapt.cache import LlmCache

        LlmCache(store, "off").close()
    script = f'{mount} || exit 99; shift; exec "$@"'
    proc = subprocess.run(["unshare", "-rm", "sh", "-c", script, "sh", str(store), sys.executable, "-c", _OPEN,
                           str(store), str(REPO / "cache" / "llm")], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert says in proc.stdout and str(store) in proc.stdout and "delete the folder" not in proc.stdout


def test_committed_records_are_checked_once_per_process(tmp_path, monkeypatch) -> None:
    """verify re-opens the cache per row: at 10,000 records that was seconds per open."""
    from pipeline.adapt import cache as llm_cache

    calls = []
    read = llm_cache.read_record
    monkeypatch.setattr(llm_cache, "read_record", lambda path: calls.append(path) or read(path))
    records = tmp_path / "llm"
    shutil.copytree(REPO / "tests" / "golden" / "llm", records)
    for _ in range(3):
        LlmCache(tmp_path, "replay", records).close()
    assert len(calls) == len(list(records.glob("*.json"))) > 0
    touched = sorted(records.glob("*.json"))[0]
    touched.write_text(touched.read_text() + "\n")  # another size: checked again
    LlmCache(tmp_path, "replay", records).close()
    assert calls[-1] == touched


def test_every_provider_replays_by_default() -> None:
    from tests.test_sim import config

    assert {config(f"llm={name}").llm.cache.mode for name in ("rules", "qwen_plus", "openai_compatible",
                                                                "smollm2")} == {"replay"}


def test_credentials_in_a_url_are_refused_and_never_written(tmp_path, mlflow_db) -> None:
    proc = run_cli("stage=control", "llm=openai_compatible", "llm.base_url=http://alice:hunter22@127.0.0.1:9/v1",
                   mlflow_uri=mlflow_db, out_dir=tmp_path / "o")
    assert proc.returncode == 2 and len(error_lines(proc)) == 1 and "llm.base_url" in error_lines(proc)[0]
    assert "hunter22" not in proc.stdout + proc.stderr and not (tmp_path / "o").exists()


def test_ctrl_c_mid_verify_keeps_the_rows_already_checked(tmp_path) -> None:
    """SIGINT during row 2 (a 300 s drive): exit 130, and verify.csv holds row 1 (it held nothing)."""
    import signal
    import time

    from tests.test_faults import _interruptible

    ledger = _ledger(tmp_path / "ledger.csv", {"sim.timeout_s": "0.3"})
    rows = ledger.read_text().splitlines()
    slow = rows[1].replace('""sim.timeout_s"": ""0.3""', '""sim.timeout_s"": ""300"", ""terrain.goal_x"": ""100""')
    ledger.write_text("\n".join([*rows, slow]) + "\n")
    table = tmp_path / "v" / "verify.csv"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "stage=verify", f"verify.ledger={ledger}",
                             f"tracking.mlflow.uri=sqlite:///{tmp_path / 'm.db'}", f"hydra.run.dir={tmp_path / 'v'}"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=_interruptible)
    deadline = time.monotonic() + 180
    while not table.exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.5)
    time.sleep(3)  # inside row 2's episode
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=60)
    assert proc.returncode == 130
    with table.open() as f:
        assert [r["row"] for r in csv.DictReader(f)] == ["1"]


def test_a_record_nested_past_the_parsers_depth_is_a_problem_not_a_crash(tmp_path) -> None:
    """'[' × 100,000 as a committed record, and as an answer inside one: each a named problem at open and
    in ``cache verify``."""
    records = tmp_path / "llm"
    records.mkdir()
    (records / f"{'a' * 64}.json").write_text("[" * 100000)
    with pytest.raises(InputError, match="not a JSON cache record"):
        LlmCache(tmp_path, "replay", records)
    proc = subprocess.run([sys.executable, "-m", "pipeline.adapt.cache", "--dir", str(tmp_path), "verify"],
                          capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 1 and "not a JSON cache record (RecursionError" in proc.stdout, proc.stderr[-1000:]
    assert "Traceback" not in proc.stderr
