"""Neural kinematics: Table I loss terms, the window protocol, data generation, training, export, bad input."""

import json

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from pipeline import CONF_DIR
from pipeline.errors import InputError
from pipeline.kinematics import dataset as ds
from pipeline.kinematics.evaluation import per_step_rmse, windows
from pipeline.kinematics.features import n_inputs
from pipeline.kinematics.losses import LossWeights, clip, loss_terms, total_loss
from pipeline.kinematics.model import export, load_checkpoint
from pipeline.kinematics.training import NetworkSpec, train
from pipeline.kinematics.weights import check_compatible
from pipeline.stages.datagen import generate
from tests.conftest import error_lines, mlflow_runs, run_cli

W = LossWeights(w_fit=(1.0, 1.0, 1.0, 1.0, 1.0), over=2.0, sm=3.0, mag=0.5, delta=3.0, reg=0.1)
ZERO, ONE = torch.zeros(5), torch.ones(5)


def config(*overrides: str):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONF_DIR)):
        return compose("config", overrides=list(overrides))


def terms(pred, target, trend=(0.0,), params=(), std=ONE, mean=ZERO, weights=W):
    return loss_terms(torch.tensor(pred, dtype=torch.float32), torch.tensor(target, dtype=torch.float32), mean,
                      std, torch.tensor(trend, dtype=torch.float32), weights, list(params))


# ------------------------------------------------------------------------------------ Table I by hand
def test_fit_is_weighted_mse() -> None:
    t = terms([[1.0, 2.0, 0, 0, 0]], [[0.0, 0.0, 0, 0, 0]])
    assert t["fit"].item() == pytest.approx(1.0 + 4.0)
    w = LossWeights((2.0, 0.5, 1, 1, 1), 0, 0, 0, 3.0, 0)
    assert terms([[1.0, 2.0, 0, 0, 0]], [[0.0] * 5], weights=w)["fit"].item() == pytest.approx(2.0 + 2.0)
    # two samples: the mean over the batch
    assert terms([[1.0, 0, 0, 0, 0], [3.0, 0, 0, 0, 0]], [[0.0] * 5] * 2, trend=(0, 0))["fit"].item() == 5.0


def test_overshoot_penalises_only_forward_bias() -> None:
    assert terms([[0.3, 0, 0, 0, 0]], [[0.1, 0, 0, 0, 0]])["over"].item() == pytest.approx(2.0 * 0.2**2)
    assert terms([[0.1, 0, 0, 0, 0]], [[0.3, 0, 0, 0, 0]])["over"].item() == 0.0
    # the term is in normalised units: the same normalised bias costs the same whatever σ_x is
    std = torch.tensor([0.5, 1, 1, 1, 1.0])
    assert terms([[0.6, 0, 0, 0, 0]], [[0.2, 0, 0, 0, 0]], std=std)["over"].item() == pytest.approx(2.0 * 0.4**2)


def test_smoothness_aligns_with_the_trend() -> None:
    assert terms([[0.3, 0, 0, 0, 0]], [[0.3, 0, 0, 0, 0]], trend=(0.1,))["sm"].item() == pytest.approx(3.0 * 0.04)


def test_magnitude_uses_the_clipped_increment() -> None:
    np.testing.assert_allclose(clip(torch.tensor([-5.0, -1.0, 0.5, 4.0]), 3.0).numpy(), [-3.0, -1.0, 0.5, 3.0])
    assert terms([[5.0, -1.0, 0, 0, 0]], [[0.0] * 5])["mag"].item() == pytest.approx(0.5 * (9 + 1))


def test_regulariser_and_loss_types() -> None:
    params = [torch.tensor([[1.0, 2.0]]), torch.tensor([3.0])]
    t = terms([[1.0, 0, 0, 0, 0]], [[0.0] * 5], trend=(0.5,), params=params)
    assert t["reg"].item() == pytest.approx(0.1 * (1 + 4 + 9))
    assert total_loss(t, 1).item() == pytest.approx(t["fit"].item())
    assert total_loss(t, 2).item() == pytest.approx(sum(t[k].item() for k in ("fit", "over", "mag", "reg")))
    assert total_loss(t, 3).item() == pytest.approx(total_loss(t, 2).item() + t["sm"].item())
    with pytest.raises(ValueError, match="loss type 4"):
        total_loss(t, 4)
    # leave-one-term-out: Type 3 without L_over, and no leaving out a term the type does not have
    assert total_loss(t, "3-over").item() == pytest.approx(total_loss(t, 3).item() - t["over"].item())
    with pytest.raises(ValueError, match="has no term 'sm'"):
        total_loss(t, "2-sm")


# ---------------------------------------------------------------------------- the window protocol
def _line_dataset(T: int = 25) -> ds.Dataset:
    """One episode moving +0.1 m per step in x, nothing else; B_t consistent with it."""
    k, n_m = 4, 2
    x = 0.1 * np.arange(T + 1)
    state = np.zeros((T + 1, 5))
    state[:, 0] = x
    hist = np.zeros((T, k, 8))
    for t in range(T):
        for i in range(k):
            hist[t, i, 0] = x[max(t - k + 1 + i, 0)] - x[t]
    arrays = {"height_sequence": np.zeros((T, 2 * n_m + 1)), "history": hist, "u": np.tile([1.0, 0, 0], (T, 1)),
              "state": state[:-1], "next_state": state[1:], "episode": np.zeros(T, int), "step": np.arange(T),
              "terrain_id": np.zeros(T, int), "seed": np.zeros(T, int), "is_validation": np.ones(T, bool)}
    return ds.Dataset(arrays, {"n_m": n_m, "k": k})


def test_window_protocol_recovers_a_known_error() -> None:
    data = _line_dataset(25)
    assert len(windows(data, 10)) == 2  # S = ⌊25/10⌋
    e = 0.01

    def biased(x: np.ndarray) -> np.ndarray:
        out = np.zeros((len(x), 5))
        out[:, 0] = 0.1 + e
        out[:, 3] = -e
        return out

    rmse = per_step_rmse(data, biased, 10, 0.1)
    np.testing.assert_allclose(rmse["x"], e * np.arange(1, 11), rtol=1e-9)  # the error accumulates open-loop
    np.testing.assert_allclose(rmse["front_flipper"], e * np.arange(1, 11), rtol=1e-9)
    np.testing.assert_allclose(rmse["z"], 0.0)
    kinematic = per_step_rmse(data, None, 10, 0.1)  # x += v·Δt = 0.1 exactly
    np.testing.assert_allclose(kinematic["x"], 0.0, atol=1e-12)


# ----------------------------------------------------------------- generation, training, export
@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    cfg = config("data.samples=400", "data.max_episode_s=12")
    data = generate(cfg)
    path = ds.save(data, tmp_path_factory.mktemp("data") / "small.npz")
    return cfg, data, path


def test_generation_is_deterministic_and_split_by_episode(small_dataset) -> None:
    cfg, data, path = small_dataset
    again = generate(cfg)
    for k in ds.COLUMNS:
        assert np.array_equal(data.arrays[k], again.arrays[k]), k
    tr, te = data.train_validation()
    assert te.n > 0 and tr.n > 0
    assert not set(np.unique(tr.arrays["episode"])) & set(np.unique(te.arrays["episode"]))
    loaded = ds.load(path)
    assert loaded.card == data.card and loaded.n == 400
    assert set(data.card["samples_per_terrain"]) == {"stairs_up", "stairs_down"}  # the paper's: stairs only
    # the card states the geometry drawn (what "inside / outside the training range" is read against)
    assert data.card["terrain_ranges"]["stairs_up"] == {"riser": [0.15, 0.2], "tread": [0.28, 0.3]}
    # s_{t+1} of one step is s_t of the next within an episode
    a = data.arrays
    same = a["episode"][1:] == a["episode"][:-1]
    np.testing.assert_array_equal(a["next_state"][:-1][same], a["state"][1:][same])


def test_training_reduces_the_loss_and_is_seeded(small_dataset, tmp_path) -> None:
    _, data, _ = small_dataset
    tr, te = data.train_validation()
    mcfg = NetworkSpec.from_config(config("model.train.max_epochs=120", "model.train.patience=1000",
                                          "model.train.lr=1e-3", "model.flippers=learned").model)  # the formula's
    m1, r1 = train(mcfg, tr, te, seed=5, loss_type=3)
    m2, r2 = train(mcfg, tr, te, seed=5, loss_type=3)
    assert r1["history"][-1]["train_total"] < 0.5 * r1["history"][0]["train_total"]
    assert r1["history"] == r2["history"]
    x = np.random.default_rng(0).normal(size=(4, n_inputs(data.card["n_m"], data.card["k"])))
    np.testing.assert_array_equal(m1.predict(x), m2.predict(x))

    # the export reproduces the model without training code: ONNX checks, weights.npz by its formula
    import onnx

    files = export(m1, r1["meta"], tmp_path / "model")
    onnx.checker.check_model(onnx.load(str(tmp_path / "model" / "model.onnx")))
    w = np.load(files[0])
    meta = json.loads(str(w["meta"]))
    h = np.tanh(w["W0"] @ ((x - w["in_mean"]) / w["in_std"]).T + w["b0"][:, None])
    for i in range(1, meta["blocks"] + 1):
        h = h + np.tanh(w[f"W{i}"] @ h + w[f"b{i}"][:, None])
    y = ((w["W_head"] @ h + w["b_head"][:, None]).T * w["out_std"] + w["out_mean"])
    np.testing.assert_allclose(y, m1.predict(x), rtol=1e-4, atol=1e-6)
    loaded, meta2 = load_checkpoint(tmp_path / "model" / "model.pt")
    np.testing.assert_array_equal(loaded.predict(x), m1.predict(x))
    check_compatible(meta2, data.card, "test")
    with pytest.raises(InputError, match="n_m"):
        check_compatible({**meta2, "n_m": 16}, data.card, "test")
    with pytest.raises(InputError, match="k=2"):
        check_compatible(meta2, {**data.card, "k": 2}, "test")


@pytest.mark.parametrize(
    ("edit", "names"),
    [
        (lambda z: z.pop("u"), "missing column(s) ['u']"),
        (lambda z: z.__setitem__("state", np.where(np.arange(len(z["state"]))[:, None] == 3, np.nan, z["state"])),
         "column 'state' has NaN/inf in 1 row"),
        (lambda z: z.__setitem__("height_sequence", z["height_sequence"][:, :-2]), "column 'height_sequence'"),
        (lambda z: z.__setitem__("card", json.dumps({**json.loads(str(z["card"])), "k": 6})), "column 'history'"),
    ],
    ids=["missing", "nan", "shape", "k_mismatch"],
)
def test_bad_dataset_names_the_field(small_dataset, tmp_path, edit, names) -> None:
    _, _, path = small_dataset
    z = dict(np.load(path))
    edit(z)
    bad = tmp_path / "bad.npz"
    np.savez(bad, **z)
    with pytest.raises(InputError, match=names.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")
                       .replace("]", r"\]")):
        ds.load(bad)


@pytest.mark.long(seconds=45)
def test_ablation_smoke_end_to_end(tmp_path, mlflow_db) -> None:
    store = f"data.store={tmp_path / 'store'}"
    gen = run_cli("stage=datagen", "+experiment=smoke", store, mlflow_uri=mlflow_db, out_dir=tmp_path / "datagen")
    assert gen.returncode == 0, gen.stderr
    out = tmp_path / "ablation"
    proc = run_cli("stage=ablation", "+experiment=smoke", store, "model.train.max_epochs=60", "ablation.seeds=[0]",
                   mlflow_uri=mlflow_db, out_dir=out)  # 5 models of 60 epochs, 1 seed: the structure, not the numbers
    assert proc.returncode == 0, proc.stderr
    m = json.loads((out / "metrics.json").read_text())
    for c in ("x", "z", "pitch", "front_flipper", "rear_flipper"):
        for suffix in ("type1", "type2", "type3", "type3_std", "type3-over", "type3_kinematic_flippers", "kinematic"):
            assert f"rmse_{c}_step10_{suffix}" in m
        assert m[f"rmse_{c}_step10_type3"] >= m[f"rmse_{c}_step1_type3"] * 0.999  # open-loop error grows
    assert m["rmse_x_step10_type1"] < 0.2  # metres after 1 s open loop: a model, not noise
    assert (out / "rmse_per_step.csv").read_text().count("\n") == 1 + 6 * 5 * 10
    a = json.loads((out / "ablation.json").read_text())
    assert a["variants"] == ["1", "2", "3", "3-over", "3+kinematic"] and a["test_windows"] == m["test_windows"] > 10
    for c in ("front_flipper", "rear_flipper"):  # kinematic flippers: the commanded integration, within the limits
        hybrid, commanded = (np.array(a["rmse"][v][c]["mean"]) for v in ("3+kinematic", "kinematic"))
        assert np.all(hybrid <= commanded * 1.001) and hybrid[-1] > 0.5 * commanded[-1]
    # the test episodes are a dataset of their own: another seed, another hash than train/validation
    assert a["splits"]["test"]["dataset_hash"] != a["splits"]["train_validation_dataset_hash"]
    assert a["splits"]["train"]["episodes"] > a["splits"]["validation"]["episodes"] >= 1
    for variant, per_comp in a["rmse"].items():
        for r in per_comp.values():
            assert len(r["mean"]) == len(r["ci90"]) == 10
            if variant != "kinematic":  # the bootstrap interval of the mean over seeds brackets it
                assert all(lo <= mu <= hi for mu, (lo, hi) in zip(r["mean"], r["ci90"], strict=True))
    assert set(a["step_h_vs_type3"]) == {"1", "2", "3-over", "3+kinematic", "kinematic"}
    assert (out / "rmse_per_step.png").stat().st_size > 20_000 and (out / "trajectories_3x3.png").exists()
    [run] = [r for r in mlflow_runs(mlflow_db) if r.data.tags.get("hydra.output_dir") == str(out)]
    assert run.info.status == "FINISHED" and "rmse_x_step10_type3" in run.data.metrics


def test_train_without_a_dataset_and_no_build_names_the_command(tmp_path, mlflow_db) -> None:
    proc = run_cli("stage=train", f"data.store={tmp_path}/empty", "stores.build_missing=false", mlflow_uri=mlflow_db,
                   out_dir=tmp_path / "o")
    [line] = error_lines(proc)
    assert proc.returncode == 2 and line.startswith(f"error: stage=train needs the dataset (not in {tmp_path}/empty/")
    assert "run `lgnmpc stage=datagen` with this config first" in line
