"""Long-term learning: decoder, autoencoder, the training loop, torchrun/DDP, export.

Everything runs on tiny data made here (generated pictures at 64 px), never a download.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from media import free_port

from vismem.core.errors import VismemError
from vismem.core.sizes import format_size, parse_size
from vismem.models.augment import Augment, resize_frame
from vismem.models.autoencoder import (
    Autoencoder,
    is_training_checkpoint,
    load_autoencoder,
    normalize,
    write_checkpoint,
)
from vismem.models.decoder import Decoder, decoder_widths
from vismem.models.distributed import all_reduce, distributed_job, union
from vismem.models.encoders import ENCODERS, encoder_info
from vismem.models.train import TrainConfig
from vismem.models.train_data import scan_corpus
from vismem.models.train_outputs import DEBUG_ENV, state_digest
from vismem.tools.cli import main
from vismem.tools.train import DERIVED_FIELDS, FIELDS_WITHOUT_FLAG, build_parser, config_from_args

SIZE = 64
TINY = ["--input-size", str(SIZE), "--decoder-width", "4", "--batch-size", "2", "--workers", "0", "--quiet"]


def picture(seed: int, width: int = 96, height: int = 80) -> np.ndarray:
    """A BGR test picture: a colour gradient with a few filled shapes."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    image = np.stack(
        [
            (x / width) * rng.uniform(80, 255),
            (y / height) * rng.uniform(80, 255),
            np.full_like(x, rng.uniform(0, 255)),
        ],
        axis=-1,
    ).astype(np.uint8)
    for _ in range(3):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        centre = (int(rng.integers(10, width - 10)), int(rng.integers(10, height - 10)))
        if rng.random() < 0.5:
            cv2.circle(image, centre, int(rng.integers(5, 20)), colour, -1)
        else:
            cv2.rectangle(image, centre, (centre[0] + 15, centre[1] + 12), colour, -1)
    return image


def image_folder(root: Path, count: int = 6, broken: bool = False) -> Path:
    """``count`` pictures in nested folders (png and jpg), optionally one undecodable file."""
    (root / "sub").mkdir(parents=True, exist_ok=True)
    for i in range(count):
        folder = root / "sub" if i % 2 else root
        cv2.imwrite(str(folder / f"img{i}.{'png' if i % 3 else 'jpg'}"), picture(i))
    if broken:
        (root / "broken.jpg").write_bytes(b"\xff\xd8 this is not a jpeg")
    return root


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# ------------------------------------------------------------------------------ the model


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_decoder_restores_the_input_resolution_for_every_backbone(name: str) -> None:
    torch.manual_seed(0)
    model = Autoencoder(name, decoder_width=2).eval()
    for width, height in ((SIZE, SIZE), (96, 64)):
        x = torch.randn(1, 3, height, width)
        with torch.no_grad():
            feature = model.encode(x)
            assert feature.shape == (1, *encoder_info(name).feature_shape(width, height))
            assert model(x).shape == x.shape
    assert len(model.decoder.blocks) == 5  # stride 32 = five x2 upsamplings
    assert not any(p.requires_grad for p in model.encoder.parameters())


def test_decoder_widths_and_trainable_encoder() -> None:
    assert decoder_widths(32, 16) == [256, 128, 64, 32, 16]
    with pytest.raises(ValueError):
        decoder_widths(24)
    assert Decoder(320, 32, 4)(torch.zeros(2, 320, 2, 3)).shape == (2, 3, 64, 96)
    model = Autoencoder("mobilenet_v3_small", decoder_width=2, train_encoder=True)
    trainable = [p for p in model.encoder.parameters() if p.requires_grad]
    assert trainable and all(p.grad is None for p in trainable)
    model.train()
    assert model.encoder.training  # a trained encoder updates its batch-norm statistics
    frozen = Autoencoder("mobilenet_v3_small", decoder_width=2).train()
    assert not frozen.encoder.training and frozen.decoder.training


def test_a_few_steps_lower_the_reconstruction_loss() -> None:
    torch.manual_seed(0)
    model = Autoencoder(decoder_width=4)
    info = encoder_info("efficientnet_lite0")
    images = torch.stack(
        [
            torch.from_numpy(cv2.resize(picture(i), (SIZE, SIZE))[:, :, ::-1].transpose(2, 0, 1).copy())
            for i in range(4)
        ]
    )
    x = normalize(images, info)
    optimizer = torch.optim.AdamW(model.decoder.parameters(), lr=1e-2)
    losses = []
    for _ in range(25):
        loss = torch.nn.functional.mse_loss(model(x), x)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses


# --------------------------------------------------------------------------------- data


def test_scanning_images_videos_and_coco_layout(tmp_path: Path) -> None:
    folder = image_folder(tmp_path / "mixed", count=3)
    writer = cv2.VideoWriter(str(folder / "sub" / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (96, 80))
    for i in range(20):
        writer.write(picture(100 + i))
    writer.release()
    (folder / "notes.txt").write_text("not an image")
    corpus = scan_corpus(TrainConfig(data=[str(folder)], out=tmp_path / "o", frame_step=5, val_fraction=0.25))
    names = sorted(item.name for item in corpus.train + corpus.val)
    assert len(names) == 3 + 4 and sum("clip.avi@" in n for n in names) == 4  # frames 0, 5, 10, 15
    assert len(corpus.val) == 2 and len(corpus.blobs) == 4
    excluded = scan_corpus(TrainConfig(data=[str(folder)], out=tmp_path / "o", exclude=["*.avi"]))
    assert len(excluded.train) + len(excluded.val) == 3

    coco = tmp_path / "coco"
    image_folder(coco / "train2017", count=4)
    image_folder(coco / "val2017", count=2)
    (coco / "annotations").mkdir()
    (coco / "annotations" / "instances_train2017.json").write_text("{}")
    corpus = scan_corpus(TrainConfig(data=[str(coco)], out=tmp_path / "o"))
    assert len(corpus.train) == 4 and len(corpus.val) == 2
    assert all("train2017" in i.name for i in corpus.train) and all("val2017" in i.name for i in corpus.val)


@pytest.mark.parametrize("case", ["missing", "empty", "undecodable", "lonely"])
def test_empty_or_unreadable_dataset_is_one_line_naming_the_path(tmp_path: Path, capsys, case: str) -> None:
    data = tmp_path / "data"
    if case != "missing":
        data.mkdir()
    if case == "empty":
        (data / "readme.txt").write_text("no pictures here")
    if case == "undecodable":
        for i in range(3):
            (data / f"bad{i}.png").write_bytes(b"garbage")
    if case == "lonely":
        cv2.imwrite(str(data / "one.png"), picture(0))
    code, _, err = run_cli(["train", "--data", str(data), "--out", str(tmp_path / "run"), *TINY], capsys)
    assert code == 2
    assert err.count("\n") == 1 and str(data) in err and "Traceback" not in err, err
    assert not (tmp_path / "run" / "last.pt").exists()


def test_undecodable_image_is_skipped_and_counted(tmp_path: Path, capsys) -> None:
    data = image_folder(tmp_path / "data", count=5, broken=True)
    code, out, _ = run_cli(
        [
            "train",
            "--data",
            str(data),
            "--out",
            str(tmp_path / "run"),
            "--epochs",
            "1",
            "--val-fraction",
            "0",
            *TINY,
        ],
        capsys,
    )
    assert code == 0
    assert "skipped 1 image(s) that failed to decode" in out and "broken.jpg" in out
    config = json.loads((tmp_path / "run" / "last.json").read_text())
    assert config["data"]["skipped"] == [str(data / "broken.jpg")]


def test_augmentation_is_drawn_from_the_generator_and_can_be_switched_off() -> None:
    image = picture(7, width=120, height=90)
    augment = Augment(crop_scale=0.25, hflip=0.5, vflip=0.5, blur=1.0, brightness=0.3)
    first = augment(image, np.random.default_rng([1, 2, 3]), 64, 48)
    again = augment(image, np.random.default_rng([1, 2, 3]), 64, 48)
    other = augment(image, np.random.default_rng([1, 2, 4]), 64, 48)
    assert first.shape == (48, 64, 3) and first.dtype == np.uint8
    assert np.array_equal(first, again) and not np.array_equal(first, other)
    # no crop, flip, blur or gain: exactly the runtime's resize of the whole frame
    off = Augment(crop_scale=1.0, hflip=0.0, vflip=0.0, blur=0.0, brightness=0.0)
    assert np.array_equal(off(image, np.random.default_rng(0), 64, 48), resize_frame(image, 64, 48))
    assert np.array_equal(resize_frame(image, 120, 90), image)


# ------------------------------------------------------------------- checkpoints and resume


def test_checkpoints_load_with_weights_only_and_resume_matches_an_uninterrupted_run(
    tmp_path: Path, capsys
) -> None:
    data = str(image_folder(tmp_path / "data", count=7))
    base = ["train", "--data", data, "--epochs", "2", "--seed", "3", *TINY]

    assert run_cli([*base, "--out", str(tmp_path / "straight")], capsys)[0] == 0
    assert run_cli([*base, "--out", str(tmp_path / "split"), "--stop-after-epochs", "1"], capsys)[0] == 0
    halfway = torch.load(tmp_path / "split" / "last.pt", weights_only=True)
    assert halfway["epoch"] == 1 and halfway["step"] == 3  # 6 training images, batch 2
    code, out, _ = run_cli([*base, "--out", str(tmp_path / "split"), "--resume"], capsys)
    assert code == 0 and "resuming from" in out

    straight = torch.load(tmp_path / "straight" / "last.pt", weights_only=True)
    resumed = torch.load(tmp_path / "split" / "last.pt", weights_only=True)
    assert (resumed["epoch"], resumed["step"]) == (straight["epoch"], straight["step"]) == (2, 6)
    assert straight["model"].keys() == resumed["model"].keys()
    for key, value in straight["model"].items():
        assert torch.equal(value, resumed["model"][key]), key
    assert [h["train_loss"] for h in straight["history"]] == [h["train_loss"] for h in resumed["history"]]

    for name in ("last", "best"):
        record = torch.load(tmp_path / "straight" / f"{name}.pt", weights_only=True)
        assert record["format"] == "vismem-train-checkpoint" and all(
            isinstance(v, torch.Tensor) for v in record["model"].values()
        )
        config = json.loads((tmp_path / "straight" / f"{name}.json").read_text())
        assert config["model"]["encoder"] == "efficientnet_lite0" and config["input"]["width"] == SIZE
        assert is_training_checkpoint(tmp_path / "straight" / f"{name}.pt")
    model, _ = load_autoencoder(tmp_path / "straight" / "last.pt")
    assert model.decoder.width == 4
    plain = tmp_path / "backbone.pt"  # a plain state dict is not mistaken for a training checkpoint
    torch.save({"state_dict": model.encoder.state_dict()}, plain)
    assert not is_training_checkpoint(plain) and not is_training_checkpoint(tmp_path / "missing.pt")

    # a finished run resumed again trains nothing; a different architecture is refused
    assert run_cli([*base, "--out", str(tmp_path / "split"), "--resume"], capsys)[0] == 0
    code, _, err = run_cli(
        [
            "train",
            "--data",
            data,
            "--out",
            str(tmp_path / "split"),
            "--resume",
            *TINY[:2],
            "--decoder-width",
            "8",
            *TINY[4:],
        ],
        capsys,
    )
    assert code == 2 and "decoder_width" in err
    code, _, err = run_cli([*base, "--out", str(tmp_path / "split")], capsys)
    assert code == 2 and "--resume" in err


def test_checkpoints_are_written_atomically_and_flushed_to_the_disk(tmp_path: Path, monkeypatch) -> None:
    flushed = []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: flushed.append(fd) or real_fsync(fd))
    path = tmp_path / "run" / "last.pt"
    write_checkpoint(path, {"model": {"w": torch.ones(2)}, "epoch": 1}, {"format": "vismem-train-checkpoint"})
    assert len(flushed) == 2  # the .pt and its .json
    assert sorted(p.name for p in path.parent.iterdir()) == ["last.json", "last.pt"]  # no temporary file
    assert torch.load(path, weights_only=True)["epoch"] == 1
    assert json.loads(path.with_suffix(".json").read_text()) == {"format": "vismem-train-checkpoint"}
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(VismemError, match="cannot write checkpoint") as error:
        write_checkpoint(blocker / "last.pt", {"epoch": 1}, {})
    assert "\n" not in str(error.value) and str(blocker) in str(error.value)


# ------------------------------------------------------------------------------ torchrun


def test_two_process_gloo_run_ends_with_identical_weights_and_one_checkpoint(tmp_path: Path) -> None:
    data = image_folder(tmp_path / "data", count=9)
    debug, out = tmp_path / "ranks", tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nnodes",
        "1",
        "--nproc-per-node",
        "2",
        "--master-addr",
        "127.0.0.1",
        "--master-port",
        str(free_port()),
        "-m",
        "vismem.tools.train",
        "--data",
        str(data),
        "--out",
        str(out),
        "--epochs",
        "2",
        "--device",
        "cpu",
        *TINY,
    ]
    env = {**os.environ, DEBUG_ENV: str(debug), "OMP_NUM_THREADS": "1"}
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-4000:]
    ranks = [json.loads((debug / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2] and {r["backend"] for r in ranks} == {"gloo"}
    assert ranks[0]["sha256"] == ranks[1]["sha256"]
    assert ranks[0]["step"] == ranks[1]["step"] == 2 * 2  # 8 training images / 2 ranks / batch 2, 2 epochs
    assert [r["checkpoints_written"] for r in ranks] == [2, 0]  # rank 0 only, once per epoch
    assert sorted(p.name for p in out.iterdir()) == ["best.json", "best.pt", "last.json", "last.pt"]
    assert result.stdout.count("epoch 2/2:") == 1  # rank 0 logs, rank 1 is quiet
    saved, _ = load_autoencoder(out / "last.pt")
    assert state_digest(saved) == ranks[0]["sha256"]
    assert json.loads((out / "last.json").read_text())["training"]["world_size"] == 2


def test_a_run_without_torchrun_is_a_job_of_one_process(monkeypatch) -> None:
    monkeypatch.delenv("RANK", raising=False)
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    with distributed_job("cpu") as job:
        assert (job.rank, job.world_size, job.master, job.initialised) == (0, 1, True, False)
        assert job.device.type == "cpu"
        total = torch.tensor([2.0, 3.0])
        assert all_reduce(total, job) is total and total.tolist() == [2.0, 3.0]
        assert union({"a.jpg"}, job) == {"a.jpg"}


# -------------------------------------------------------------------------------- export


def test_export_from_a_training_checkpoint_writes_decoder_onnx(tmp_path: Path, capsys) -> None:
    import onnxruntime

    from vismem.runtime.bundle import load_bundle

    data = image_folder(tmp_path / "data", count=4)
    run = tmp_path / "run"
    assert (
        run_cli(
            [
                "train",
                "--data",
                str(data),
                "--out",
                str(run),
                "--epochs",
                "1",
                "--preview",
                str(tmp_path / "preview.png"),
                *TINY,
            ],
            capsys,
        )[0]
        == 0
    )
    preview = cv2.imread(str(tmp_path / "preview.png"))
    # held-out then training images, each row of inputs above its reconstructions
    assert preview is not None and preview.shape[:2] == (4 * (SIZE + 4), 8 * (SIZE + 4))

    bundle_dir = tmp_path / "bundle"
    code, out, err = run_cli(
        ["export", "--out", str(bundle_dir), "--checkpoint", str(run / "best.pt"), "--memory-size", "4"],
        capsys,
    )
    assert code == 0, err
    bundle = load_bundle(bundle_dir)
    assert (bundle.input.width, bundle.input.height) == (SIZE, SIZE)  # the size it was trained at
    graph = bundle.manifest["graphs"]["decoder"]
    assert (
        graph["file"] == "decoder.onnx" and graph["inputs"] == ["feature"] and graph["outputs"] == ["image"]
    )
    assert (
        "decoder.onnx" in bundle.manifest["files"]
        and bundle.manifest["parity"]["decoder_max_rel_diff"] < 1e-3
    )
    assert bundle.manifest["backbone"]["weights"] == str(run / "best.pt")
    session = onnxruntime.InferenceSession(
        str(bundle_dir / "decoder.onnx"), providers=["CPUExecutionProvider"]
    )
    image = session.run(["image"], {"feature": np.zeros((1, *bundle.feature_shape), np.float32)})[0]
    assert image.shape == (1, 3, SIZE, SIZE)

    code, _, err = run_cli(
        [
            "export",
            "--out",
            str(tmp_path / "b2"),
            "--checkpoint",
            str(run / "best.pt"),
            "--backbone",
            "resnet18",
        ],
        capsys,
    )
    assert code == 2 and "efficientnet_lite0" in err


# -------------------------------------------------------------------------- command line


def test_flags_take_their_defaults_from_the_config_dataclass() -> None:
    parser = build_parser()
    parsed = config_from_args(parser.parse_args(["--data", "d", "--out", "o"]))
    assert parsed == TrainConfig(data=["d"], out=Path("o"))  # every default is the dataclass's own
    helps = {action.dest: action.help for action in parser._actions}
    fields = {spec.name for spec in dataclasses.fields(TrainConfig)}
    assert fields - helps.keys() == set(DERIVED_FIELDS) - {"resume"} | set(FIELDS_WITHOUT_FLAG)
    assert helps["val_fraction"].endswith("(default 0.05; 0: none)")
    assert helps["vflip"].endswith("(default 0)") and helps["input_size"].endswith("(default 256)")
    assert "(default efficientnet_lite0)" in helps["encoder"]

    flags = [
        "--data",
        "a",
        "b",
        "--out",
        "o",
        "--backbone",
        "resnet18",
        "--input-size",
        "320x256",
        "--lr",
        "0.01",
        "--exclude",
        "x*",
        "--exclude",
        "y",
        "--train-encoder",
        "--vflip",
        "0.2",
        "--resume",
        "--quiet",
    ]
    parsed = config_from_args(parser.parse_args(flags))
    assert (parsed.data, parsed.encoder, parsed.train_encoder) == (["a", "b"], "resnet18", True)
    assert (parsed.input_width, parsed.input_height, parsed.lr, parsed.vflip) == (320, 256, 0.01, 0.2)
    assert (parsed.exclude, parsed.resume, parsed.progress) == (["x*", "y"], Path("o/last.pt"), False)
    assert parsed.min_lr_ratio == TrainConfig(data=[], out=Path()).min_lr_ratio  # no flag
    resumed = config_from_args(parser.parse_args(["--data", "a", "--out", "o", "--resume", "ck.pt"]))
    assert resumed.resume == Path("ck.pt")


def test_input_sizes_parse_as_width_by_height() -> None:
    assert parse_size("256") == (256, 256) and parse_size(" 320 x 256 ") == (320, 256)
    assert parse_size("96X64") == (96, 64)
    assert format_size(256, 256) == "256" and format_size(320, 256) == "320x256"
    for bad in ("", "x256", "256x", "2.5", "-64"):
        with pytest.raises(VismemError, match="PX or WIDTHxHEIGHT"):
            parse_size(bad)
