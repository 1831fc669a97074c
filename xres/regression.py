"""CI regression check: a small fixed sweep with the shipped checkpoint must not fall below the
areas recorded in the repository (``xres/assets/regression.json``) by more than a tolerance,
on the illumination pairs, the viewpoint pairs and overall (a model can hold its overall area
while losing the viewpoint pairs, as the first demo model did).

    python -m xres.regression              # check (exit 1 on a regression)
    python -m xres.regression --record     # measure and write the record (after retraining)
    python -m xres.regression --checkpoint other.pt   # check another checkpoint
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from xres.assets import asset_path

RECORD = asset_path("regression.json")
# the fixed sweep: synthetic evaluation set (its own cache folder), two resolutions
SWEEP = {"sequences": 4, "seed": 0, "size": 640, "resolutions": [320, 480], "top": 2000}
TOLERANCE = 0.10  # each split's area may fall at most this much (of 5) below the record
SPLITS = ("i", "v", "overall")


def measure(
    checkpoint: str | Path, sweep: dict = SWEEP, workdir: str | Path | None = None
) -> dict[int, dict[str, float]]:
    """Area per split (``i``, ``v``, ``overall``) per resolution of the fixed sweep, via
    ``xres sweep``."""
    from click.testing import CliRunner

    from xres.cli import cli

    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        root = Path(tmp) / "synthetic"
        out = Path(tmp) / "summary.json"
        runner = CliRunner()
        synth = runner.invoke(
            cli,
            [
                "synth",
                str(root),
                "--sequences",
                str(sweep["sequences"]),
                "--seed",
                str(sweep["seed"]),
                "--size",
                str(sweep["size"]),
            ],
        )
        if synth.exit_code != 0:
            raise RuntimeError(f"xres synth failed: {synth.output.strip()}")
        args = [
            "sweep",
            "--dataset",
            "synthetic",
            "--root",
            str(root),
            "--checkpoint",
            str(checkpoint),
            "--resolutions",
            ",".join(map(str, sweep["resolutions"])),
            "--top",
            str(sweep["top"]),
            "--runs-dir",
            str(Path(tmp) / "runs"),
            "--json",
            str(out),
        ]
        result = runner.invoke(cli, args)
        if result.exit_code != 0:
            raise RuntimeError(f"xres sweep failed: {result.output.strip()}")
        summary = json.loads(out.read_text())
    return {
        int(r["resolution"]): {k: float(r["area"][k]) for k in SPLITS}
        for r in summary["resolutions"]
    }


def _splits(areas) -> dict[str, float]:
    """``{split: area}``; a bare number is an overall area (records before the per-split
    check)."""
    return areas if isinstance(areas, dict) else {"overall": areas}


def compare(measured: dict, recorded: dict, tolerance: float = TOLERANCE) -> list[str]:
    """Lines naming every resolution and split whose area fell more than ``tolerance`` below
    the record."""
    names = {"i": "illumination", "v": "viewpoint", "overall": "overall"}
    problems = []
    for res, areas in sorted(recorded.items(), key=lambda kv: int(kv[0])):
        got = measured.get(int(res))
        if got is None:
            problems.append(f"{res} px: not measured")
            continue
        got = _splits(got)
        for split, area in _splits(areas).items():
            value = got.get(split)
            if value is None:
                problems.append(f"{res} px: {names[split]} area not measured")
            elif value < area - tolerance:
                problems.append(
                    f"{res} px: {names[split]} area {value:.3f} < recorded {area:.3f} - {tolerance}"
                )
    return problems


def _shown(measured: dict) -> str:
    return ", ".join(
        f"{k} px " + " ".join(f"{s} {v:.3f}" for s, v in _splits(a).items())
        for k, a in sorted(measured.items())
    )


def main(argv=None) -> int:
    from xres.assets import demo_checkpoint

    parser = argparse.ArgumentParser(description="CI regression check of the shipped model")
    parser.add_argument("--checkpoint", default=None, help="default: the shipped demo model")
    parser.add_argument("--record", action="store_true", help="write the record instead")
    parser.add_argument("--record-file", type=Path, default=RECORD)
    args = parser.parse_args(argv)
    checkpoint = Path(args.checkpoint) if args.checkpoint else demo_checkpoint()
    measured = measure(checkpoint)
    if args.record:
        args.record_file.write_text(
            json.dumps(
                {
                    "sweep": SWEEP,
                    "tolerance": TOLERANCE,
                    "areas": {
                        str(k): {s: round(v, 4) for s, v in a.items()} for k, a in measured.items()
                    },
                },
                indent=1,
            )
            + "\n"
        )
        print(f"recorded {measured} -> {args.record_file}")
        return 0
    record = json.loads(args.record_file.read_text())
    problems = compare(measured, record["areas"], record.get("tolerance", TOLERANCE))
    shown = _shown(measured)
    if problems:
        print(f"regression check FAILED ({checkpoint.name}: {shown}): " + "; ".join(problems))
        return 1
    print(
        f"regression check passed ({checkpoint.name}: {shown}; record "
        f"{record['areas']}, tolerance {record.get('tolerance', TOLERANCE)})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
