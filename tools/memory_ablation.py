"""Reproduce the paper's memory ablations (section VII-A to VII-C) with ``vismem.models.memory``.

Two random tensors f1 and f2 are written into a fresh memory in the paper's schedule (f1 five
times, then f2 five times; gamma_r = gamma_w = 5). After every write both are read back and
their reading accuracy S^c(r, f) = cos(read(f), f) (eq. reading-accuracy) is recorded, for:

- writing protocol: tangent writing vector vs softmax(gamma * D) (section VII-A);
- memory capacity: small vs large N, without the usage vector (section VII-B);
- usage vector: small N with vs without it (section VII-C).

Run: ``python -m vismem.tools.memory_ablation --out DIR`` (needs the ``train`` extra: torch and
matplotlib). Writes one PNG per experiment and ``ablation.json`` with the curves.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import torch

from vismem.models.memory import MemoryConfig, VisualMemory


@dataclass(frozen=True)
class Variant:
    """One memory configuration in an experiment, with its legend label."""

    label: str
    config: MemoryConfig


def reading_accuracy(memory: VisualMemory, feature: torch.Tensor) -> float:
    """S^c(r, f): cosine between the memory's recall of f and f itself."""
    readout = memory.read(feature).readout
    return float(torch.nn.functional.cosine_similarity(readout.flatten(), feature.flatten(), dim=0))


def run_schedule(
    config: MemoryConfig,
    feature_shape: tuple[int, int, int] = (64, 8, 8),
    writes_each: int = 5,
    rounds: int = 1,
    seed: int = 0,
) -> dict[str, list[float]]:
    """Write f1 then f2 ``writes_each`` times each (repeated ``rounds`` times); accuracy after each write."""
    generator = torch.Generator().manual_seed(seed)
    memory = VisualMemory(feature_shape, config, generator=generator)
    tensors = {
        "f1": torch.randn(feature_shape, generator=generator),
        "f2": torch.randn(feature_shape, generator=generator),
    }
    curves: dict[str, list[float]] = {"f1": [], "f2": [], "written": []}
    for _ in range(rounds):
        for name in ("f1", "f2"):
            for _ in range(writes_each):
                memory.write(tensors[name])
                curves["written"].append(name)
                for probe in ("f1", "f2"):
                    curves[probe].append(reading_accuracy(memory, tensors[probe]))
    return curves


def experiments(small: int = 2, large: int = 20, size: int = 10) -> dict[str, list[Variant]]:
    """The three comparisons of sections VII-A to VII-C."""
    return {
        "writing_protocol": [
            Variant(f"tangent write (N={size})", MemoryConfig(size=size, use_usage=False)),
            Variant(
                f"softmax write (N={size})", MemoryConfig(size=size, tangent_write=False, use_usage=False)
            ),
        ],
        "memory_capacity": [
            Variant(f"small capacity (N={small})", MemoryConfig(size=small, use_usage=False)),
            Variant(f"large capacity (N={large})", MemoryConfig(size=large, use_usage=False)),
        ],
        "usage_vector": [
            Variant(f"N={small} without usage", MemoryConfig(size=small, use_usage=False)),
            Variant(f"N={small} with usage", MemoryConfig(size=small, use_usage=True)),
        ],
    }


def run_experiments(
    seed: int = 0, rounds: int = 1, **sizes: int
) -> dict[str, dict[str, dict[str, list[float]]]]:
    """Curves for every variant of every experiment, same seed (so the same f1, f2) throughout."""
    return {
        name: {variant.label: run_schedule(variant.config, rounds=rounds, seed=seed) for variant in variants}
        for name, variants in experiments(**sizes).items()
    }


def plot_experiment(name: str, curves: dict[str, dict[str, list[float]]], path: Path) -> None:
    """One figure in the style of the paper's ablation plots: accuracy of f1 and f2 vs number of writes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(curves), figsize=(5.0 * len(curves), 3.6), sharey=True)
    for axis, (label, curve) in zip(axes, curves.items()):
        writes = range(1, len(curve["f1"]) + 1)
        axis.plot(writes, curve["f1"], "o-", label=r"$S^c(r_1, f_1)$")
        axis.plot(writes, curve["f2"], "s--", label=r"$S^c(r_2, f_2)$")
        for index, written in enumerate(curve["written"], start=1):
            if written == "f2" and (index == 1 or curve["written"][index - 2] == "f1"):
                axis.axvline(index - 0.5, color="grey", linewidth=0.8, linestyle=":")
        axis.set_title(label)
        axis.set_xlabel("number of writes")
        axis.set_ylim(-0.05, 1.05)
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("reading accuracy (cosine)")
    axes[0].legend(loc="lower left")
    figure.suptitle(name.replace("_", " "))
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run the three experiments, write the PNGs and curves, print the final accuracies."""
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=Path("ablation"), help="output folder for PNGs and ablation.json"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed for f1, f2 and the initial memory")
    parser.add_argument(
        "--rounds", type=int, default=1, help="repeat the f1x5, f2x5 schedule this many times"
    )
    parser.add_argument("--small", type=int, default=2, help="small capacity N")
    parser.add_argument("--large", type=int, default=20, help="large capacity N")
    parser.add_argument("--size", type=int, default=10, help="capacity N for the writing-protocol experiment")
    args = parser.parse_args(argv)
    results = run_experiments(
        seed=args.seed, rounds=args.rounds, small=args.small, large=args.large, size=args.size
    )
    args.out.mkdir(parents=True, exist_ok=True)
    for name, curves in results.items():
        plot_experiment(name, curves, args.out / f"{name}.png")
    (args.out / "ablation.json").write_text(json.dumps(results, indent=1))
    for name, curves in results.items():
        for label, curve in curves.items():
            print(f"{name:17s} {label:26s} final S(f1)={curve['f1'][-1]:.3f} S(f2)={curve['f2'][-1]:.3f}")
    print(f"wrote {args.out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
