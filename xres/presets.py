"""Named sets of ``xres sweep`` options (``--preset NAME``).

A preset is a small dict of sweep option values, keyed by the click parameter names of
:mod:`xres.cli.sweep`. The sweep applies it as defaults (click's ``default_map``), so an option
given beside the preset overrides it; a resolution option given beside it (``--resolutions``,
``--min``, ``--max``, ``--step``) replaces the preset's whole range. The sweep prints the
expansion and stores the preset's name and what was overridden in the run's options.

What the presets do not set is what the paper did not fix either: ``--root`` (and for InLoc
``--shortlist``, ``--gt``), ``--checkpoint`` (the official ``xrcnet.pth``) and ``--device``.
xrcnet's query mode is ``partial`` by default (the official one, part of the run identity),
and HPatches' default sequences are the official list of 108 (540 pairs).
"""

from __future__ import annotations

from xres.errors import XresError

# the options that together choose the resolutions: one given replaces the preset's range
RANGE_KEYS = ("minimum", "maximum", "step", "resolutions")

PRESETS: dict[str, dict] = {
    # XRCNet's HPatches sweep: 720..3840 by 200, top 2000, the official 108 sequences
    "paper-hpatches": {
        "dataset": "hpatches",
        "method": "xrcnet",
        "minimum": 720,
        "maximum": 3840,
        "step": 200,
        "top": 2000,
        "protocol": "xres",
    },
    # the resolutions of the published InLoc results (DualRC-Net 1600, XRCNet 3000 and 3840),
    # 2000 matches per pair, the official pipeline (lifting, PnP, DensePV)
    "paper-inloc": {
        "dataset": "inloc",
        "method": "xrcnet",
        "resolutions": "1600,3000,3840",
        "top": 2000,
        "inloc_lifting": "official",
        "inloc_pnp": "official",
        "inloc_rank": "densepv",
    },
    # a CPU-sized look (well under a minute with the demo model on 2 cores)
    "quick": {
        "dataset": "synthetic",
        "synth_sequences": 2,
        "synth_size": 320,
        "resolutions": "160,240,320",
        "top": 500,
        "bootstrap": 200,
    },
}

FLAGS = {"minimum": "--min", "maximum": "--max"}  # the other keys: --key-with-dashes


def flag(key: str) -> str:
    """The command-line flag of a preset key."""
    return FLAGS.get(key, "--" + key.replace("_", "-"))


def preset(name: str) -> dict:
    """The settings of preset ``name``; XresError listing the presets for an unknown one."""
    if name not in PRESETS:
        raise XresError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    return dict(PRESETS[name])


def expand(settings: dict) -> str:
    """``--dataset hpatches --min 720 ...``: the options a preset stands for."""
    return " ".join(f"{flag(k)} {v}" for k, v in settings.items())


def help_text() -> str:
    """One clause per preset, for ``--help``."""
    return "; ".join(f"{name}: {expand(s)}" for name, s in PRESETS.items())
