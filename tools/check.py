"""vismem check: does this device compute what the export computed? The first command after copying a bundle.

Torch-free. It verifies the bundle (manifest, graph signatures, every file's sha256), then runs
the golden inputs recorded at export through every graph with the installed onnxruntime and the
chosen execution provider, and prints pass or fail with the largest deviations and the
onnxruntime, numpy and Python versions. Exit status 0 when the device reproduces the export.
"""

from __future__ import annotations

import argparse
import json
import sys

from vismem.runtime.bundle import load_bundle
from vismem.runtime.golden import check
from vismem.runtime.inference import FeatureExtractor, fp16_cosine_line
from vismem.tools.cli import NumberRange, OneLineParser
from vismem.tools.run import add_dft_argument, add_fp16_argument

#: A relative deviation: more than nothing, less than all.
TOLERANCE = NumberRange(float, 0, 1, open_low=True, open_high=True)


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = OneLineParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("--bundle", required=True, help="bundle folder written by 'vismem export'")
    parser.add_argument(
        "--provider",
        action="append",
        metavar="EP",
        help="execution provider: cpu (default), openvino, cuda, tensorrt; repeat to list fallbacks",
    )
    add_dft_argument(parser)
    add_fp16_argument(parser)
    parser.add_argument(
        "--tolerance",
        type=TOLERANCE,
        help="largest relative deviation of a graph's float output on recorded inputs "
        "(default: the bundle's, 1e-5)",
    )
    parser.add_argument(
        "--sequence-tolerance",
        type=TOLERANCE,
        help="the same for the scores of the free-running 50-frame sequence, where kernel rounding "
        "grows where two cubes compete (default: the bundle's, 1e-4)",
    )
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")
    return parser


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    args = build_parser(prog).parse_args(argv)
    bundle = load_bundle(args.bundle)
    report = check(bundle, args.provider, args.tolerance, args.sequence_tolerance, args.dft, args.fp16)
    fp16_line = fp16_cosine_line(FeatureExtractor(bundle, args.provider, fp16=True)) if args.fp16 else None
    if args.json:
        print(
            json.dumps(
                {
                    "passed": report.passed,
                    "max_deviation": report.max_deviation,
                    "deviations": report.deviations,
                    "limits": report.limits,
                    "failures": report.failures,
                    "versions": report.versions,
                    "providers": report.providers,
                    "lowering": report.lowering,
                    "fp16": fp16_line,
                }
            )
        )
        return 0 if report.passed else 1
    versions = ", ".join(f"{name} {value}" for name, value in report.versions.items())
    print(
        f"{bundle.path}: {versions}; providers {', '.join(report.providers)}; {report.lowering} DFT lowering"
    )
    if fp16_line:
        print(fp16_line)
    worst = sorted(report.deviations.items(), key=lambda item: -item[1])[:3]
    print("largest deviations: " + ", ".join(f"{name} {value:.1e}" for name, value in worst))
    for failure in report.failures:
        print(f"fails: {failure}")
    verdict = "PASS" if report.passed else "FAIL"
    tolerances = sorted(set(report.limits.values()))
    print(
        f"{verdict}: max deviation {report.max_deviation:.1e} "
        f"(tolerances {', '.join(f'{t:g}' for t in tolerances)}), "
        f"{len(report.mismatches)} integer outputs differ"
    )
    return 0 if report.passed else 1


if __name__ == "__main__":  # python -m: errors as one line, like the vismem command
    from vismem.tools.cli import main as cli_main

    raise SystemExit(cli_main(["check", *sys.argv[1:]]))
