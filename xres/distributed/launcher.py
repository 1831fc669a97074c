"""The ``torchrun`` command line that ``xres sweep --launcher torchrun`` prints."""

from __future__ import annotations

from collections.abc import Sequence


def torchrun_command(
    sweep_args: Sequence[str],
    nproc_per_node: str,
    nnodes: str = "1",
    rdzv_endpoint: str | None = None,
    max_restarts: int | None = None,
    rdzv_id: str = "xres-sweep",
) -> str:
    """The shell command that runs ``xres sweep SWEEP_ARGS`` under torchrun.

    One node: ``torchrun --standalone``; several: c10d rendezvous at ``rdzv_endpoint``
    (default ``"$MASTER_ADDR:29500"``, expanded by the shell).
    """
    import shlex

    parts = ["torchrun"]
    if str(nnodes) == "1" and rdzv_endpoint is None:
        parts += ["--standalone", "--nproc-per-node", str(nproc_per_node)]
    else:
        endpoint = shlex.quote(rdzv_endpoint) if rdzv_endpoint else '"$MASTER_ADDR:29500"'
        parts += [
            "--nnodes",
            shlex.quote(str(nnodes)),
            "--nproc-per-node",
            str(nproc_per_node),
            "--rdzv-backend",
            "c10d",
            "--rdzv-endpoint",
            endpoint,
            "--rdzv-id",
            rdzv_id,
        ]
    if max_restarts is not None:
        parts += ["--max-restarts", str(int(max_restarts))]
    parts += ["-m", "xres", "sweep"] + [shlex.quote(str(a)) for a in sweep_args]
    return " ".join(parts)
