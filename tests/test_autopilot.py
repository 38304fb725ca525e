"""ACT: shapes and masking, normalisation and rotation round trips, the tiny config
overfitting two recorded demonstrations (and flying them again in the twin), checkpoints
in a fresh process, and the train / eval / bench commands."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import OVERFIT_SEEDS, OVERFIT_TASK, recorded_rows, rerecord
from flyinghand.groundstation.autopilot.config import ACTConfig, named_config
from flyinghand.groundstation.autopilot.features import from_policy, to_policy
from flyinghand.groundstation.autopilot.model import ACT, act_loss
from flyinghand.groundstation.autopilot.normalize import Normalizer
from flyinghand.groundstation.autopilot.policy import ACTPolicy
from flyinghand.groundstation.cli import main
from flyinghand.shared.rotations import quat_to_matrix

TINY = named_config("tiny")
OVERFIT_LOSS = 0.1
"""Training loss (L1 + 10 KL, normalised units) the tiny config must reach on two episodes."""


def _inputs(cfg: ACTConfig, b: int = 3):
    torch.manual_seed(0)
    images = torch.randn(b, 2, 3, *cfg.image_hw)
    state = torch.randn(b, 10)
    actions = torch.randn(b, cfg.chunk, 10)
    is_pad = torch.zeros(b, cfg.chunk, dtype=torch.bool)
    is_pad[0, -5:] = True
    return images, state, actions, is_pad


def test_shapes_and_padding_mask():
    model = ACT(TINY, cameras=2).eval()
    images, state, actions, is_pad = _inputs(TINY)
    pred, mu, logvar = model(images, state, actions, is_pad)
    assert pred.shape == (3, TINY.chunk, 10) and mu.shape == logvar.shape == (3, TINY.latent)
    inference, none_mu, _ = model(images, state)
    assert inference.shape == (3, TINY.chunk, 10) and none_mu is None
    # Padded steps change neither the posterior nor the loss.
    scrambled = actions.clone()
    scrambled[0, -5:] += 100.0
    mu2, _ = model.encode_latent(state, scrambled, is_pad)
    assert torch.allclose(mu, mu2, atol=1e-5) and not torch.allclose(
        mu[0], model.encode_latent(state, scrambled, torch.zeros_like(is_pad))[0][0]
    )
    loss, parts = act_loss(pred, actions, is_pad, mu, logvar, TINY.kl_weight)
    loss2, _ = act_loss(pred, scrambled, is_pad, mu, logvar, TINY.kl_weight)
    assert torch.isclose(loss, loss2) and parts["kl"] >= 0
    unmasked, _ = act_loss(pred, scrambled, torch.zeros_like(is_pad), mu, logvar, 10.0)
    assert unmasked > loss + 0.1


def test_paper_config_is_the_papers_model():
    cfg = named_config("paper")
    assert (cfg.hidden, cfg.feedforward, cfg.heads, cfg.encoder_layers) == (512, 3200, 8, 4)
    assert (cfg.chunk, cfg.latent, cfg.kl_weight, cfg.image_hw) == (100, 32, 10.0, (480, 640))
    n = sum(p.numel() for p in ACT(cfg, cameras=2).parameters())
    assert 45e6 < n < 60e6  # ACT is ~52 M parameters with ResNet-18
    with pytest.raises(ValueError, match="unknown ACT config 'huge'"):
        named_config("huge")


def test_normalisation_round_trips_and_floors_the_std():
    rng = np.random.default_rng(0)
    x = rng.normal([1.0, -2.0, 0.5], [0.3, 2.0, 0.0], size=(500, 3))  # a constant last dim
    norm = Normalizer.fit(x, std_floor=1e-2)
    assert norm.std[2] == pytest.approx(1e-2)
    assert np.allclose(norm.unnormalize(norm.normalize(x)), x)
    t = torch.as_tensor(x, dtype=torch.float64)
    assert torch.allclose(norm.unnormalize(norm.normalize(t)), t)
    assert np.allclose(Normalizer.from_dict(norm.to_dict()).mean, norm.mean)
    with pytest.raises(ValueError, match="non-finite"):
        Normalizer.fit(np.array([[np.nan, 1.0]]), 1e-2)


def test_rotation_representation_round_trips():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    v = np.concatenate([rng.normal(size=(50, 3)), q, rng.uniform(0, 1, (50, 1))], axis=1)
    back = from_policy(to_policy(v))
    assert np.allclose(back[:, :3], v[:, :3]) and np.allclose(back[:, 7], v[:, 7])
    for a, b in zip(back[:, 3:7], v[:, 3:7], strict=True):
        assert np.allclose(quat_to_matrix(a), quat_to_matrix(b), atol=1e-9)  # q and -q alike
    # Any 6 numbers decode to a rotation (what an imperfect network outputs).
    noisy = to_policy(v) + rng.normal(0, 0.2, (50, 10))
    for r in from_policy(noisy)[:, 3:7]:
        assert np.isclose(np.linalg.norm(r), 1.0)


def test_tiny_config_overfits_two_demos(tiny_policy_run):
    run, result = tiny_policy_run
    assert result.final_train_loss < OVERFIT_LOSS, result.final_train_loss
    assert result.history["train"][0] > 10 * result.final_train_loss
    assert (run / "best.pt").is_file() and (run / "loss.png").stat().st_size > 10_000
    stored = json.loads((run / "train.json").read_text())
    assert stored["config"]["name"] == "tiny" and stored["val_episodes"] == []


def test_the_overfit_policy_flies_its_demo_to_the_demos_final_pose(tiny_policy_run, demo_dataset):
    """Closed loop in the twin on the demo's own seed: the policy's own predictions (images
    and measured pose in, chunks out) bring the EE to where the demonstration ended."""
    from flyinghand.groundstation.autopilot.evaluate import evaluate
    from flyinghand.groundstation.replay import load_episode

    run, _ = tiny_policy_run
    policy = ACTPolicy.load(run)
    demo = load_episode(demo_dataset, 0)
    results = evaluate(
        policy, OVERFIT_TASK, 1, seed=OVERFIT_SEEDS[0], out=run / "e", videos=1, progress=False
    )
    final_gap = np.linalg.norm(np.array(results[0].final_ee_pos) - demo.state[-1, :3])
    assert final_gap < 0.03, f"final EE {final_gap * 100:.1f} cm from the demo's"
    assert results[0].frames > 100 and (run / "e" / "trials.json").exists()
    assert (run / "e" / f"trial-{OVERFIT_SEEDS[0]:04d}.mp4").stat().st_size > 10_000


def test_checkpoint_loads_in_a_fresh_process(tiny_policy_run, demo_dataset):
    import pyarrow.parquet as pq
    from flyinghand.groundstation.dataset.layout import data_path

    run, _ = tiny_policy_run
    row = pq.read_table(data_path(demo_dataset, 0)).slice(40, 1).to_pylist()[0]
    jpegs = {
        k.rsplit(".", 1)[-1]: v["bytes"]
        for k, v in row.items()
        if k.startswith("observation.images")
    }
    state = np.array(row["observation.state"])
    here = ACTPolicy.load(run).predict(jpegs, state)
    np.savez(
        run / "probe.npz",
        state=state,
        **{f"jpeg_{k}": np.frombuffer(v, np.uint8) for k, v in jpegs.items()},
    )
    code = (
        "import sys, numpy as np\n"
        "from flyinghand.groundstation.autopilot.policy import ACTPolicy\n"
        "d = np.load(sys.argv[2])\n"
        "jpegs = {k[5:]: d[k].tobytes() for k in d.files if k.startswith('jpeg_')}\n"
        "np.save(sys.argv[3], ACTPolicy.load(sys.argv[1]).predict(jpegs, d['state']))\n"
    )
    subprocess.run(
        [sys.executable, "-c", code, str(run), str(run / "probe.npz"), str(run / "there.npy")],
        check=True,
        timeout=120,
    )
    there = np.load(run / "there.npy")
    assert here.shape == (TINY.chunk, 8) and np.allclose(here, there, atol=1e-6)
    # The first predicted target is near the demo's own next command (it was trained on it).
    assert np.linalg.norm(here[0, :3] - np.array(row["action"])[:3]) < 0.05


def test_train_command_resumes_and_refuses_to_overwrite(demo_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    args = [
        "train",
        "--dataset",
        str(demo_dataset),
        "--out",
        str(run),
        "--config",
        "tiny",
        "--eval-every",
        "5",
        "--no-progress",
    ]
    assert main([*args, "--steps", "10"]) == 0
    assert "trained 10 steps" in capsys.readouterr().out
    assert main([*args, "--steps", "10"]) == 2
    assert "already holds a training run" in capsys.readouterr().err
    assert main([*args, "--steps", "15", "--resume"]) == 0
    out = capsys.readouterr().out
    assert "trained 15 steps" in out
    # Peg-in-hole demos hold the peg (gripper 1) at one orientation: said, not hidden in a mean.
    assert "training L1 per action group (normalised, last 50 steps): position " in out
    assert "gripper constant in this dataset: not learned" in out
    assert "rotation constant in this dataset: not learned" in out
    history = json.loads((run / "history.json").read_text())
    assert history["step"] == list(range(1, 16))  # continued, not restarted
    assert all(len(history[f"train_{g}"]) == 15 for g in ("position", "rotation", "gripper"))
    stored = json.loads((run / "train.json").read_text())
    assert "gripper" in stored["constant_action_columns"]
    assert main([*args, "--steps", "20", "--resume", "--space", "joint"]) == 2
    assert "other settings (space): resume it with the same --config and --space" in (
        capsys.readouterr().err
    )
    assert (
        main(
            [
                "train",
                "--dataset",
                str(tmp_path / "nope"),
                "--out",
                str(tmp_path / "r2"),
                "--config",
                "tiny",
                "--steps",
                "1",
            ]
        )
        == 2
    )
    assert "is not a dataset" in capsys.readouterr().err
    assert main(["eval", "--policy", str(tmp_path / "nope"), "--task", "peg_in_hole"]) == 2
    assert "no policy checkpoint" in capsys.readouterr().err


def test_bench_policy_prints_a_table_and_writes_json(tmp_path, capsys):
    path = tmp_path / "policy.json"
    assert (
        main(
            [
                "bench",
                "policy",
                "--configs",
                "tiny",
                "--chunks",
                "5",
                "--train-steps",
                "3",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    assert "tiny_inference_ms_p99" in capsys.readouterr().out
    figures = json.loads(path.read_text())
    assert 0 < figures["tiny_inference_ms_p50"] <= figures["tiny_inference_ms_p99"]
    assert figures["tiny_train_steps_per_s"] > 0
    # Counted FLOPs: a training step (3x a forward at batch 16, CVAE encoder included) does at
    # least 3 x 16 inference queries' work, and not vastly more.
    query, step = figures["tiny_inference_gflop"] * 1e9, figures["tiny_train_step_tflop"] * 1e12
    assert query > 0
    assert 3 * 16 * query <= step < 3 * 16 * query * 1.5


def test_loss_is_reported_per_action_group():
    from flyinghand.groundstation.autopilot.model import l1_by_group
    from flyinghand.groundstation.autopilot.train import constant_columns, constant_summary

    target = torch.zeros(2, 4, 10)
    pred = target.clone()
    pred[..., 0] = 0.6  # only x is off
    is_pad = torch.zeros(2, 4, dtype=torch.bool)
    is_pad[1] = True  # a padded sample counts for nothing
    pred[1] = 9.0
    l1, groups = l1_by_group(pred, target, is_pad)
    assert float(l1) == pytest.approx(0.06)  # the ten-column mean: looks 3.3x smaller
    assert groups == pytest.approx({"position": 0.2, "rotation": 0.0, "gripper": 0.0})

    actions = np.random.default_rng(0).normal(size=(30, 10))
    actions[:, 3:9] = [1, 0, 0, 0, 1, 0]
    actions[:, 1] = 0.5
    assert constant_columns(actions) == ["y", "r11", "r21", "r31", "r12", "r22", "r32"]
    assert constant_summary(constant_columns(actions)) == [
        "position: y constant in this dataset: not learned",
        "rotation constant in this dataset: not learned",
    ]


def _trainer_for(root, cfg=TINY):
    from flyinghand.groundstation.autopilot.data import ChunkDataset, load_episodes
    from flyinghand.groundstation.autopilot.train import Trainer

    episodes = load_episodes(root, cfg.image_hw)
    state = Normalizer.fit(np.concatenate([e.state for e in episodes]), cfg.std_floor)
    action = Normalizer.fit(np.concatenate([e.action for e in episodes]), cfg.std_floor)
    ds = ChunkDataset(episodes, cfg.chunk, cfg.image_hw)
    return Trainer(cfg, ds, None, state, action, "cpu", seed=0)


def _training_inputs(trainer, row: int):
    from flyinghand.groundstation.autopilot.train import _batch

    images, state, _, _ = trainer._prepare(_batch(trainer.train_ds, [row], "cpu"), False)
    return images, state


def _flight_inputs(policy, rows, row: int):
    """What the policy sees in flight for recorded row ``row``: the camera's own JPEGs."""
    values, jpegs = rows
    by_camera = {k.rsplit(".", 1)[-1]: j[row] for k, j in jpegs.items()}
    return policy.inputs(by_camera, np.array(values["observation.state"][row]))


@pytest.mark.parametrize("row", [0, 137, 300])
def test_training_sees_what_flight_sees_for_a_recorded_jpeg_frame(demo_dataset, row):
    """Same decode path, size and normalisation: the tensors are equal, both cameras."""
    trainer = _trainer_for(demo_dataset)
    flight_images, flight_state = _flight_inputs(
        trainer.policy({}), recorded_rows(demo_dataset), row
    )
    train_images, train_state = _training_inputs(trainer, row)
    assert flight_images.shape == train_images.shape == (1, 2, 3, *TINY.image_hw)
    assert torch.equal(flight_images, train_images)
    assert torch.allclose(flight_state, train_state, atol=1e-4)  # float32 vs float64 order
    # Real 60x80 detail, not a blown-up 8x10 decode: neighbouring pixels differ.
    assert flight_images.diff(dim=-1).abs().mean() > 0.05


def test_training_from_video_sees_flights_frame_up_to_the_codec(demo_dataset, tmp_path):
    """The same frames recorded as H.264 instead: training decodes the MP4, flight the
    camera's JPEG; after the one shared resize they differ only by the codecs' noise."""
    rows, n = recorded_rows(demo_dataset), 60
    rerecord(tmp_path / "video", rows, [("peg", range(n))])
    trainer = _trainer_for(tmp_path / "video")
    policy = trainer.policy({})
    for row in (0, 31, n - 1):
        flight, _ = _flight_inputs(policy, rows, row)
        train, _ = _training_inputs(trainer, row)
        diff = (flight - train).abs()
        assert diff.mean() < 0.03, float(diff.mean())  # ~0.5 % of the normalised range
        assert float(diff.max()) < 0.5


def test_training_on_five_episodes_validates_on_a_held_out_one(demo_dataset, tmp_path):
    """Five episodes or more get a validation split (its indices once crashed train.json)."""
    from flyinghand.groundstation.autopilot.train import train

    spans = [("peg", range(40 * e, 40 * e + 40)) for e in range(5)]
    root = rerecord(tmp_path / "five", recorded_rows(demo_dataset), spans, "jpeg")
    result = train(root, tmp_path / "run", TINY, 4, eval_every=2, progress=False)
    stored = json.loads((tmp_path / "run" / "train.json").read_text())
    assert len(stored["val_episodes"]) == 1 and len(stored["train_episodes"]) == 4
    assert set(stored["val_episodes"]) | set(stored["train_episodes"]) == set(range(5))
    assert result.history["val_step"] == [2, 4] and len(result.history["val_position"]) == 2
