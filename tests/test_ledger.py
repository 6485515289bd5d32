"""The committed report's promise: its ledger's episodes replay offline, bit for bit, from the committed
LLM records alone. CI replays the smoke-scale golden (tests/golden/, `make golden`) in strict replay
with the network unshared; the full ledger (reports/runs.csv) replays with `make verify`."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.adapt.cache import LlmCache, read_record
from pipeline.errors import InputError
from pipeline.results import ledger_keys, read_ledger, write_ledger
from tests.conftest import REPO, error_lines, offline_env, run_cli

GOLDEN = REPO / "tests" / "golden"
LEDGERS = ((REPO / "reports" / "runs.csv", REPO / "cache" / "llm"), (GOLDEN / "runs.csv", GOLDEN / "llm"))


def _unshared() -> list[str]:
    """A prefix that runs a command in a new network namespace (no interface but a down loopback)."""
    ok = shutil.which("unshare") and subprocess.run(["unshare", "-rn", "true"], capture_output=True).returncode == 0
    return ["unshare", "-rn"] if ok else []


@pytest.mark.parametrize(("ledger", "records"), LEDGERS, ids=["reports", "golden"])
def test_the_committed_records_are_exactly_what_the_ledger_uses(ledger: Path, records: Path) -> None:
    keys = ledger_keys([ledger])
    assert keys, f"{ledger} names no LLM cache key"
    committed = {p.stem for p in records.glob("*.json")}
    assert set(keys) <= committed, f"keys of {ledger} not committed in {records}: {sorted(set(keys) - committed)[:3]}"
    assert committed <= set(keys), f"records no ledger uses: {sorted(committed - set(keys))[:3]}"
    assert all(not read_record(p)[1] for p in records.glob("*.json"))


def verify(*overrides: str, mlflow_uri: str, out: Path) -> subprocess.CompletedProcess:
    return run_cli("stage=verify", *overrides, "verify.regenerate=make golden", mlflow_uri=mlflow_uri, out_dir=out,
                   env=offline_env(), timeout=1500, prefix=_unshared())


@pytest.mark.long(seconds=170)
def test_the_golden_replays_offline_bit_for_bit(tmp_path, mlflow_db) -> None:
    """Every golden row (comparison, generalisation course, best sweep trial, SmolLM2's regulator episodes and
    course, a preference episode of the fine-tuned model) re-run in strict replay: the
    models, data and policy rebuilt from config (into a root of its own, as in a fresh clone: the checkout's
    stores are neither read nor written), no network namespace, every metric identical."""
    rows = read_ledger(GOLDEN / "runs.csv")
    (tmp_path / "root").mkdir()
    (tmp_path / "root" / "data").symlink_to(REPO / "data")  # a clone's committed inputs, without its stores
    proc = verify(f"verify.ledger={GOLDEN / 'runs.csv'}", f"verify.records={GOLDEN / 'llm'}",
                  f"paths.root={tmp_path / 'root'}", mlflow_uri=mlflow_db, out=tmp_path)
    assert proc.returncode == 0, "the golden no longer replays; if the change is intended, run `make golden` and " \
        f"commit tests/golden/:\n{proc.stdout[-3000:]}\n{proc.stderr[-2000:]}"
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["rows_checked"] == metrics["rows_identical"] == len(rows) >= 14 and metrics["cache_misses"] == 0
    assert {r["section"] for r in rows} == {"comparison", "generalization", "sweep", "regulators", "preferences"}
    assert "| identical |" in proc.stdout
    # SmolLM2's recorded answers replay with the default install: no llama-cpp, no server, no network
    smol = [r for r in rows if r["llm"] == "smollm2"]
    assert len(smol) == 4 and all(r["llm_keys"] for r in smol)
    # and the fine-tuned model's, which replays without transformers (not in the CI install) or its weights
    [preference] = [r for r in rows if r["section"] == "preferences"]
    assert preference["llm"] == "smollm2_ft" and preference["llm_keys"]
    assert not list(tmp_path.rglob("llm_server.log"))
    assert (tmp_path / "rows" / "001" / "datagen" / "metrics.json").exists()  # rebuilt, not found in the checkout


def test_a_changed_number_or_a_missing_answer_fails_verify(tmp_path, mlflow_db, trained_weights) -> None:
    rows = read_ledger(GOLDEN / "runs.csv")
    geometric = next(r for r in rows if r["controller"] == "geometric")
    write_ledger([geometric | {"max_abs_pitch": str(float(geometric["max_abs_pitch"]) + 1e-12)}], tmp_path / "l.csv")
    proc = verify(f"verify.ledger={tmp_path / 'l.csv'}", f"verify.records={GOLDEN / 'llm'}", mlflow_uri=mlflow_db,
                  out=tmp_path / "a")
    err = error_lines(proc)
    assert proc.returncode == 2 and len(err) == 1, proc.stderr[-2000:]
    assert "1 of 1 row(s)" in err[0] and "max_abs_pitch" in err[0] and "make golden" in err[0]
    adaptive = next(r for r in rows if r["controller"] == "nmpc_adaptive" and r["section"] == "comparison")
    # with the session's small model: its first question misses all the same, and no model is built for it
    overrides = json.dumps({**json.loads(adaptive["overrides"]), "model.weights": str(trained_weights)})
    write_ledger([adaptive | {"overrides": overrides}], tmp_path / "m.csv")
    (tmp_path / "none").mkdir()
    proc = verify(f"verify.ledger={tmp_path / 'm.csv'}", f"verify.records={tmp_path / 'none'}", mlflow_uri=mlflow_db,
                  out=tmp_path / "b")
    assert proc.returncode == 2 and "miss the cache" in error_lines(proc)[0]
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["cache_misses"] == 1


@pytest.mark.parametrize("tamper", ["answer", "prompt", "truncated", "schema", "renamed"])
def test_a_tampered_record_is_refused_with_its_file_name(tmp_path, tamper: str) -> None:
    source = sorted((GOLDEN / "llm").glob("*.json"))[0]
    records = tmp_path / "llm"
    records.mkdir()
    path, text = records / source.name, source.read_text()
    entry = json.loads(text)
    if tamper == "answer":
        entry["response"]["text"] += " "  # any answer, numbers or words
    elif tamper == "prompt":
        entry["request"]["messages"][-1]["content"] += " "
    elif tamper == "schema":
        entry["request"]["schema"] = 99
    elif tamper == "renamed":
        path = records / f"{'0' * 64}.json"
    path.write_text(text[: len(text) // 2] if tamper == "truncated" else json.dumps(entry))
    with pytest.raises(InputError, match=path.name) as err:
        LlmCache(tmp_path, "replay", records).close()
    expected = {"answer": "answer was edited", "prompt": "prompt or a setting was edited",
                "truncated": "not a JSON cache record", "schema": "schema version 99", "renamed": "file name"}[tamper]
    assert expected in str(err.value)


def test_a_tampered_diskcache_entry_is_refused(tmp_path) -> None:
    import diskcache

    source = sorted((GOLDEN / "llm").glob("*.json"))[0]
    with LlmCache(tmp_path, "replay", GOLDEN / "llm") as cache:
        assert cache.get(source.stem) is not None
    entry = json.loads(source.read_text())
    entry["response"]["text"] = '{"v_ref": 0.45}'
    with diskcache.Cache(str(tmp_path / ".diskcache" / "entries")) as db:
        db.set(source.stem, json.dumps(entry))
    with LlmCache(tmp_path, "off") as cache, pytest.raises(InputError, match="answer was edited"):
        cache.get(source.stem)


def test_prune_keeps_what_the_ledgers_name(tmp_path) -> None:
    records = tmp_path / "llm"
    shutil.copytree(GOLDEN / "llm", records)
    (records / f"{'a' * 64}.json").write_text("{}")
    rows = read_ledger(GOLDEN / "runs.csv")
    write_ledger(rows[:1] + [r for r in rows if r["llm_keys"]][:1], tmp_path / "one.csv")
    keep = set(ledger_keys([tmp_path / "one.csv"]))
    proc = subprocess.run([sys.executable, "-m", "pipeline.adapt.cache", "--dir", str(tmp_path), "prune",
                           "--keep", str(tmp_path / "one.csv")], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert {p.stem for p in records.glob("*.json")} == keep and keep


def test_an_offline_run_makes_no_network_attempt(tmp_path) -> None:
    """A whole stage (MLflow on SQLite, from a new database, the simulator, Rerun) with every connect and name
    lookup logged."""
    log = tmp_path / "attempts.txt"
    proc = run_cli("stage=control", "controller=geometric", "terrain=flat", "sim.timeout_s=1",
                   mlflow_uri=f"sqlite:///{tmp_path / 'mlflow.db'}", out_dir=tmp_path / "run", env=offline_env(log))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not log.exists(), log.read_text()


def test_a_corrupt_local_cache_database_is_one_clear_error(tmp_path) -> None:
    store = tmp_path / ".diskcache" / "entries"
    store.mkdir(parents=True)
    (store / "cache.db").write_bytes(b"this is not an SQLite database" * 100)
    with pytest.raises(InputError, match=r"entries: not a readable cache database .*delete the folder"):
        LlmCache(tmp_path, "replay", GOLDEN / "llm")


def test_recording_many_keys_leaves_a_bounded_number_of_lock_files(tmp_path) -> None:
    from pipeline.adapt.completion import Completion, LlmRequest

    with LlmCache(tmp_path, "record", tmp_path / "llm") as cache:
        for i in range(300):
            request = LlmRequest("rules", "m", "t", [{"role": "user", "content": f"prompt {i}"}])
            cache.complete(request, lambda: Completion('{"v_ref": 0.2}', "m", "stop", {}, 0.0, "test"),
                           lambda text: True)
        assert len(cache.stored_keys()) == 300
    assert 0 < len(list((tmp_path / ".diskcache" / "locks").iterdir())) <= 256


@pytest.mark.slow
def test_the_committed_report_replays_offline(tmp_path, mlflow_db) -> None:
    """A sample of reports/runs.csv (the adaptive comparison rows, then SmolLM2's) in strict replay, the
    paper-scale model rebuilt from config where the store lacks it (~8 min); `make verify` checks every row."""
    for section in ("comparison", "regulators"):
        proc = verify(f"verify.ledger={REPO / 'reports' / 'runs.csv'}", f"verify.records={REPO / 'cache' / 'llm'}",
                      "verify.controller=nmpc_adaptive", f"verify.section={section}", "verify.limit=2",
                      mlflow_uri=mlflow_db, out=tmp_path / section)
        assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-2000:]}"
        assert json.loads((tmp_path / section / "metrics.json").read_text())["rows_identical"] == 2


def test_a_record_edited_after_import_is_refused_and_cache_verify_names_it(tmp_path) -> None:
    """The committed records are checked on every open, not only when diskcache lacks their key."""
    from pipeline.adapt import cache as llm_cache

    records = tmp_path / "llm"
    shutil.copytree(GOLDEN / "llm", records)
    LlmCache(tmp_path, "replay", records).close()  # imported
    path = sorted(records.glob("*.json"))[0]
    entry = json.loads(path.read_text())
    entry["response"]["text"] = '{"v_ref": 0.45}'
    path.write_text(json.dumps(entry))
    with pytest.raises(InputError, match=f"{path.name}: response_sha256 is not the hash of its response"):
        LlmCache(tmp_path, "replay", records)
    assert llm_cache.main(["--dir", str(tmp_path), "verify"]) == 1


def test_a_secret_in_a_config_file_is_refused_without_echoing_it() -> None:
    from omegaconf import OmegaConf

    from pipeline.checks import check
    from pipeline.errors import ConfigError

    secret = "sk-IN-A-CONFIG-FILE-0123456789abcdef"
    with pytest.raises(ConfigError, match=r"llm\.api_key_env holds something shaped like an API key") as err:
        check(OmegaConf.create({"llm": {"api_key_env": secret}}))
    assert secret not in str(err.value)


def test_a_row_keeps_the_overrides_that_re_run_it_and_only_those() -> None:
    from pipeline.tracking.ledger import further_overrides, rerun_overrides

    task = ["+experiment=[compare,smoke]", "terrain=block", "controller=nmpc_adaptive", "repeat=1",
            "llm.cache.mode=record", "tracking.mlflow.uri=sqlite:///x.db", "~controller.guidance.schedule",
            "controller.params.v_ref=0.2"]
    further = further_overrides(task)
    assert further == {"+experiment": "smoke", "~controller.guidance.schedule": None, "controller.params.v_ref": "0.2"}
    row = {"section": "comparison", "controller": "nmpc_adaptive", "llm": "rules", "seed": "0", "repeat": "1",
           "terrain": "block", "overrides": json.dumps(further)}
    assert rerun_overrides(row) == ["stage=control", "controller=nmpc_adaptive", "llm=rules", "seed=0", "repeat=1",
                                    "terrain=block", "+experiment=smoke", "~controller.guidance.schedule",
                                    "controller.params.v_ref=0.2"]
