"""``xres sweep`` under torchrun (xres.distributed): the plan, the shards, the launcher line,
and real gloo groups of 2 and 3 CPU processes (``python -m torch.distributed.run``) whose
rows equal a single-process sweep's, also after a rank is killed and the run is rerun."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from xres import distributed
from xres.cli import cli
from xres.errors import XresError
from xres.store import PairRow, RunStore

RES = "64,96,128"
N_ROWS = 30  # 3 resolutions x 2 sequences x 5 pairs


def key_rows(folder):
    with RunStore.open(folder) as store:
        return [
            (r.resolution, r.pair, r.split, r.status, r.n_matches, tuple(r.correct))
            for r in store.rows()
        ]


def sweep_args(data, runs, name, name_flag="--run"):
    return [
        "sweep",
        "--dataset",
        "synthetic",
        "--root",
        str(data),
        "--method",
        "sift",
        "--resolutions",
        RES,
        "--runs-dir",
        str(runs),
        name_flag,
        name,
    ]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A 2-sequence, 96 px synthetic set and its single-process SIFT sweep (the reference)."""
    from xres.data.synthetic import make_synthetic

    base = tmp_path_factory.mktemp("dist")
    make_synthetic(base / "syn", sequences=2, seed=0, size=96)
    result = CliRunner().invoke(cli, sweep_args(base / "syn", base / "runs", "single"))
    assert result.exit_code == 0, result.output
    reference = key_rows(base / "runs" / "single")
    assert len(reference) == N_ROWS
    return base, reference


def torchrun(nproc, args, cwd, worker=("-m", "xres"), **env):
    """``torchrun --standalone --nproc-per-node N -m xres ARGS`` on CPU; its CompletedProcess.
    ``worker``: what each rank runs instead of ``-m xres`` (a script and its arguments)."""
    clean = {
        k: v
        for k, v in os.environ.items()
        if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
    }
    clean.update(OMP_NUM_THREADS="1", **env)
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc-per-node",
            str(nproc),
            *worker,
            *args,
        ],
        cwd=cwd,
        env=clean,
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )


# -- the plan -------------------------------------------------------------------------------
def test_assign_jobs_covers_once_and_balances():
    jobs = [(r, f"s/{i}") for r in (320, 640, 960) for i in range(12)]
    shares = distributed.assign_jobs(jobs, 3)
    flat = [k for share in shares for k in share]
    assert sorted(flat) == sorted(jobs) and len(flat) == len(set(flat))
    assert all(share == sorted(share) for share in shares)
    assert distributed.assign_jobs(list(reversed(jobs)), 3) == shares  # deterministic
    loads = [sum(r**4 for r, _ in share) for share in shares]
    assert max(loads) - min(loads) <= 960**4  # within one job
    # a contiguous split would give one rank all the 960 px jobs: 3x the balanced load
    assert max(loads) < 0.5 * sum(960**4 for _ in range(12))
    assert distributed.assign_jobs(jobs, 1) == [sorted(jobs)]
    assert distributed.assign_jobs([], 2) == [[], []]


def test_expected_costs_from_measurements():
    assert distributed.expected_costs([100, 200]) == {100: 1e8, 200: 16e8}
    fitted = distributed.expected_costs([100, 200, 400], {100: 1.0, 200: 4.0})
    assert fitted[100] == 1.0 and fitted[200] == 4.0
    assert fitted[400] == pytest.approx(16.0)  # fitted r^2
    one = distributed.expected_costs([100, 200], {100: 2.0})
    assert one[200] == pytest.approx(32.0)  # r^4 through it


def test_env_info():
    assert distributed.env_info({}) is None
    assert distributed.env_info({"WORLD_SIZE": "1", "RANK": "0"}) is None
    info = distributed.env_info(
        {"WORLD_SIZE": "4", "RANK": "3", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"}
    )
    assert (info.rank, info.world_size, info.local_rank, info.local_world_size) == (3, 4, 1, 2)
    assert not info.is_main
    with pytest.raises(XresError, match="RANK must be in 0..WORLD_SIZE-1"):
        distributed.env_info({"WORLD_SIZE": "2", "RANK": "2"})
    with pytest.raises(XresError, match="must be integers"):
        distributed.env_info({"WORLD_SIZE": "two", "RANK": "0"})
    assert distributed.rank_device("cuda", "sift", info) == ("cpu", "cpu")
    assert distributed.rank_device("cpu", "xrcnet", info) == ("cpu", "cpu")
    import torch

    if not torch.cuda.is_available():
        assert distributed.rank_device("auto", "xrcnet", info) == ("cpu", "cpu")
        with pytest.raises(XresError, match="CUDA is not available"):
            distributed.rank_device("cuda", "xrcnet", info)


# -- the group: one backend, a short wait to form it --------------------------------------------
class _FakeDist:
    """torch.distributed as a rank sees it, without forming a group: records the backend."""

    def __init__(self):
        self.backends = []

    def init_process_group(self, backend, **kwargs):
        self.backends.append(backend)

    def new_group(self, backend=None, **kwargs):
        return ("group", backend)


def mock_gpus(monkeypatch, count):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: count > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)


# (--device, --devices, GPUs each rank sees, ranks per node, nodes)
RANK_CONFIGS = [
    ("cpu", None, 0, 3, 1),
    ("cuda", None, 2, 2, 1),  # a GPU each: cuda:LOCAL_RANK
    ("cuda:0", None, 2, 2, 1),  # two ranks on one GPU
    ("cuda", None, 1, 2, 2),  # Slurm's per-task binding
    ("cuda", "cuda:0,cuda:1", 2, 2, 1),  # one --devices group for every rank
    ("cuda", "cuda:0,cuda:1;cuda:2,cuda:3", 4, 2, 1),  # the documented per-rank groups
    ("cuda", "cuda:0,cuda:1;cuda:2,cuda:3", 4, 2, 2),
]


@pytest.mark.parametrize("spec,devices,gpus,per_node,nodes", RANK_CONFIGS)
def test_every_rank_of_a_group_chooses_the_same_backend(
    monkeypatch, spec, devices, gpus, per_node, nodes
):
    import torch.distributed

    mock_gpus(monkeypatch, gpus)
    fake = _FakeDist()
    monkeypatch.setattr(torch.distributed, "init_process_group", fake.init_process_group)
    monkeypatch.setattr(torch.distributed, "new_group", fake.new_group)
    world = per_node * nodes
    used = []
    for rank in range(world):
        info = distributed.DistInfo(rank, world, rank % per_node, per_node)
        device = distributed.rank_device(spec, "xrcnet", info)[0]
        split = distributed.rank_devices(devices, info)
        used.append(split[0] if split else device)
        distributed.Group(info, used[-1])
    assert len(fake.backends) == world
    assert set(fake.backends) == {"gloo"}, list(zip(used, fake.backends))


def free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rank_env(rank, world, port, **extra):
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK")}
    env.update(
        WORLD_SIZE=str(world),
        RANK=str(rank),
        LOCAL_RANK="0",
        LOCAL_WORLD_SIZE="1",
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        OMP_NUM_THREADS="1",
        **extra,
    )
    return env


def test_a_group_that_never_forms_fails_fast_with_one_line(tmp_path, data):
    """A restarted attempt whose other rank never comes: a one-line error after the short
    init timeout (not the 2 h of the set-up), and the rows in shards stay for the next run."""
    base, _ = data
    folder = tmp_path / "runs" / "r"
    with RunStore.create(folder, {"method": "sift"}) as store:
        shard = distributed.open_shard(store.folder, 1, store.manifest)
        shard.add_row(row(64, "a/1-2", 1))
        shard.close()
    proc = subprocess.run(
        [sys.executable, "-m", "xres", *sweep_args(base / "syn", tmp_path / "runs", "r")],
        cwd=tmp_path,
        env=rank_env(0, 2, free_port(), XRES_DIST_INIT_TIMEOUT_S="2"),
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        "error: rank 0: the group of 2 ranks did not form within 2 s"
    ), proc.stderr
    assert "the next run merges them" in lines[0]
    assert distributed.shard_paths(folder) == [
        distributed.shard_folder(folder, 1) / "results.sqlite"
    ]


def test_bad_timeouts_are_one_line_errors(monkeypatch):
    for value, fragment in [("soon", "must be a number of seconds"), ("0", "must be positive")]:
        monkeypatch.setenv(distributed.INIT_TIMEOUT_ENV, value)
        with pytest.raises(XresError, match=fragment):
            distributed.Group(distributed.DistInfo(0, 2, 0, 2))


@pytest.mark.slow
def test_nodes_with_private_run_folders_are_refused_before_any_work(tmp_path, data):
    """Two "nodes" on one host: each rank's cwd is its own, so the same relative --runs-dir
    is a private folder per node. Every rank stops with one line before computing."""
    base, _ = data
    nodes = [tmp_path / "node0", tmp_path / "node1"]
    port = free_port()
    procs = []
    for rank, cwd in enumerate(nodes):
        cwd.mkdir()
        args = sweep_args(base / "syn", "runs", "p", "--run-name")
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "xres", *args],
                cwd=cwd,
                env=rank_env(rank, 2, port, XRES_DIST_SHARED_WAIT_S="0.5"),
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        )
    outs = [p.communicate(timeout=180) for p in procs]
    for proc, (stdout, stderr) in zip(procs, outs):
        assert proc.returncode == 2, stderr[-2000:]
        assert "optimal X" not in stdout
        assert "rank(s) 1 do not see the run folder runs/p" in stderr, stderr[-2000:]
        assert "nothing was computed" in stderr
    with RunStore.open(nodes[0] / "runs" / "p") as store:
        assert store.rows() == []
    assert not (nodes[0] / "runs" / "p" / distributed.SHARDS_DIR).exists()
    assert not (nodes[1] / "runs").exists()  # rank 1 wrote nothing anywhere
    assert not list((nodes[0] / "runs" / "p").glob(distributed.MARKER_PREFIX + "*"))


class _CountingGroup:
    """What run_share needs of a Group, with the counters in a dict."""

    rank, world_size, device, backend = 0, 1, "cpu", "gloo"

    def __init__(self):
        self.counts = {}

    def add(self, name, n=1):
        self.counts[name] = self.counts.get(name, 0) + n
        return self.counts[name]

    def log(self, message):
        pass

    def finished(self):
        self.add("finished")


def test_stored_row_count_leaves_out_rows_found_in_the_shard(tmp_path):
    manifest = {"method": "m", "top": 5}
    folder = tmp_path / "run"
    shard = distributed.open_shard(folder, 0, manifest)
    shard.add_row(row(64, "a/1-2", 1))  # an earlier attempt's row
    shard.close()
    share = [(64, "a/1-2"), (64, "a/1-3")]

    def run(shard, only, advance):
        advance(1, "resuming: 1 stored")  # what run_sweep does for a skip
        shard.add_row(row(64, "a/1-3", 2))
        advance(1, "64 px a/1-3")

    group = _CountingGroup()
    assert distributed.run_share(group, folder, manifest, share, run) == 1
    assert group.counts["rows"] == 1 and group.counts["done"] == 2


def test_missing_rows_after_a_merge():
    keys = [(64, "a"), (64, "b"), (96, "a")]
    assert distributed.missing_rows({(64, "a"), (96, "a")}, keys) == [(64, "b")]
    assert distributed.missing_rows(set(keys), keys) == []


def test_shards_never_use_wal(tmp_path, monkeypatch):
    from xres import store as store_module

    modes = []
    real = store_module._connect

    def spy(db, *args, **kwargs):
        conn = real(db, *args, **kwargs)
        modes.append(conn.execute("PRAGMA journal_mode").fetchone()[0])
        return conn

    monkeypatch.setattr(store_module, "_connect", spy)
    shard = distributed.open_shard(tmp_path / "run", 0, {"method": "m"})
    shard.add_row(row(64, "a/1-2", 1))
    shard.close()
    shard = distributed.open_shard(tmp_path / "run", 0, {"method": "m"})  # reopened
    shard.close()
    assert modes == ["delete", "delete"]
    assert not list((tmp_path / "run").rglob("*-wal"))


def test_only_rank_0_opens_the_main_store_on_resume(tmp_path, data, monkeypatch):
    """``--resume`` under torchrun: rank 1 gets the stored settings from rank 0 through the
    group and never opens the run's store itself (its WAL is not for several hosts)."""
    import contextlib

    from xres import console
    from xres.cli import sweep as sweep_cli

    monkeypatch.setattr(console.err, "_file", None)  # back to sys.stderr afterwards
    base, _ = data
    opened = []
    real_open = RunStore.open.__func__

    def spy(cls, path, *args, **kwargs):
        opened.append(str(path))
        return real_open(cls, path, *args, **kwargs)

    with RunStore.open(base / "runs" / "single") as store:
        manifest = store.manifest

    class Rank1:
        info = distributed.DistInfo(1, 2, 1, 2)
        is_main, rank = False, 1

        def from_main(self, step):
            return manifest  # rank 0's answer

        def agree(self, step):
            return step()

    class Reached(Exception):
        pass

    def stop(group, setup):
        raise Reached(setup["params"]["method"])

    @contextlib.contextmanager
    def session(*args, **kwargs):
        yield Rank1()

    monkeypatch.setattr(RunStore, "open", classmethod(spy))
    monkeypatch.setattr(distributed, "session", session)
    monkeypatch.setattr(sweep_cli, "_run_distributed", stop)
    for k, v in {"WORLD_SIZE": "2", "RANK": "1", "LOCAL_RANK": "1"}.items():
        monkeypatch.setenv(k, v)
    result = CliRunner().invoke(cli, ["sweep", "--resume", str(base / "runs" / "single")])
    distributed.release_messages()
    assert isinstance(result.exception, Reached), result.output
    assert str(result.exception) == "sift"  # the stored settings arrived
    assert opened == []


# -- shards ---------------------------------------------------------------------------------
def row(resolution, pair, n):
    return PairRow(resolution=resolution, pair=pair, split="i", n_matches=n)


def test_merge_shards_keeps_each_row_once(tmp_path):
    manifest = {"method": "m", "top": 5}
    store = RunStore.create(tmp_path / "run", manifest)
    store.add_row(row(64, "a/1-2", 1))
    shard0 = distributed.open_shard(store.folder, 0, manifest)
    shard0.add_row(row(64, "a/1-3", 2))
    shard1 = distributed.open_shard(store.folder, 1, manifest)
    shard1.add_row(row(64, "a/1-2", 99))  # already in the store: store wins
    shard1.add_row(row(96, "a/1-2", 3))
    shard0.close(), shard1.close()
    assert distributed.merge_shards(store) == 2
    assert [(r.resolution, r.pair, r.n_matches) for r in store.rows()] == [
        (64, "a/1-2", 1),
        (64, "a/1-3", 2),
        (96, "a/1-2", 3),
    ]
    assert not (store.folder / distributed.SHARDS_DIR).exists()
    assert distributed.merge_shards(store) == 0
    empty = distributed.shard_folder(store.folder, 3)  # killed while being created
    empty.mkdir(parents=True)
    (empty / "results.sqlite").write_bytes(b"")
    assert distributed.merge_shards(store) == 0 and not empty.exists()
    other = distributed.open_shard(store.folder, 2, {"method": "m", "top": 6})
    other.close()
    with pytest.raises(XresError, match="other settings than the run \\(top\\)"):
        distributed.merge_shards(store)
    store.close()


def test_single_process_sweep_merges_leftover_shards(tmp_path, data):
    """A killed torchrun sweep, rerun as one process: the shard's rows are merged, not redone."""
    import sqlite3

    base, reference = data
    runs = tmp_path / "runs"
    (runs / "r").mkdir(parents=True)
    with (
        sqlite3.connect(base / "runs" / "single" / "results.sqlite") as src,
        sqlite3.connect(runs / "r" / "results.sqlite") as dst,
    ):
        src.backup(dst)
    with RunStore.open(runs / "r") as store:  # 64 px: in a shard; 96 px: lost
        shard = distributed.open_shard(store.folder, 1, store.manifest)
        for r in store.rows(64):
            shard.add_row(r)
        shard.close()
        with store.conn:
            store.conn.execute("DELETE FROM pair_rows WHERE resolution IN (64, 96)")
    result = CliRunner().invoke(cli, sweep_args(base / "syn", runs, "r"))
    assert result.exit_code == 0, result.output
    assert "merged 10 row(s) from the shards" in result.stderr
    assert "resuming: 20 row(s) stored" in result.stderr
    assert key_rows(runs / "r") == reference
    assert not (runs / "r" / distributed.SHARDS_DIR).exists()


# -- the launcher line ----------------------------------------------------------------------
def test_launcher_prints_the_torchrun_command(tmp_path):
    invoke = CliRunner().invoke
    one = invoke(
        cli,
        [
            "sweep",
            "--launcher",
            "torchrun",
            "--nproc-per-node",
            "4",
            "--method",
            "sift",
            "--run",
            "big",
            "--max",
            "640",
            "--sequences",
            "i_*",
            "--sequences",
            "v_*",
            "--save-matches",
            "--max-restarts",
            "3",
        ],
    )
    assert one.exit_code == 0, one.output
    assert one.stdout.strip() == (
        "torchrun --standalone --nproc-per-node 4 --max-restarts 3 -m xres sweep "
        "--sequences 'i_*' --sequences 'v_*' --method sift --max-resolution 640 "
        "--run-name big --save-matches"
    )
    many = invoke(cli, ["sweep", "--launcher", "torchrun", "--nnodes", "2", "--device", "cuda"])
    assert many.exit_code == 0, many.output
    assert many.stdout.strip() == (
        "torchrun --nnodes 2 --nproc-per-node gpu --rdzv-backend c10d --rdzv-endpoint "
        '"$MASTER_ADDR:29500" --rdzv-id xres-sweep -m xres sweep --device cuda'
    )
    for args, fragment in [
        (["--launcher", "torchrun"], "needs --nproc-per-node"),
        (["--launcher", "torchrun", "--nproc-per-node", "0"], "expected a number >= 1"),
        (["--nproc-per-node", "2"], "only go with --launcher torchrun"),
        (
            [
                "--method",
                "sift",
                "--devices",
                "cpu",
                "--resolutions",
                "64",
                "--dataset",
                "synthetic",
                "--root",
                str(tmp_path / "s"),
                "--synth-size",
                "64",
                "--synth-sequences",
                "1",
                "--runs-dir",
                str(tmp_path / "runs"),
            ],
            "does not take several devices",
        ),
    ]:
        result = invoke(cli, ["sweep", *args])
        assert result.exit_code == 2, result.output
        assert fragment in result.stderr, result.stderr


# -- real groups of CPU processes -------------------------------------------------------------
def check_group_run(proc, folder, reference, nproc):
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("optimal X =") == 1  # the summary, from rank 0 alone
    assert f"sweep ({nproc} ranks): {N_ROWS}/{N_ROWS}" in proc.stderr
    rows = key_rows(folder)
    assert len({(r[0], r[1]) for r in rows}) == len(rows) == N_ROWS
    assert rows == reference
    assert not (folder / distributed.SHARDS_DIR).exists()
    logs = sorted(p.name for p in (folder / distributed.LOGS_DIR).iterdir())
    assert logs == [f"rank-{r:05d}.log" for r in range(nproc)]


@pytest.mark.parametrize("nproc", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_group_sweep_equals_single_process(tmp_path, data, nproc):
    base, reference = data
    proc = torchrun(
        nproc, sweep_args(base / "syn", tmp_path / "runs", "g", "--run-name"), cwd=tmp_path
    )
    check_group_run(proc, tmp_path / "runs" / "g", reference, nproc)


@pytest.fixture
def crashing_torchrun():
    """``crashing_torchrun(nproc, args, cwd, rank, at)``: torchrun of ``xres ARGS`` in which
    rank ``rank`` leaves with os._exit(3) at its ``at``-th match (each rank runs
    ``tests/crash_rank.py``, which sets ``xres.distributed.share.method_hook``)."""

    def run(nproc, args, cwd, rank, at):
        return torchrun(nproc, args, cwd, worker=(str(CRASH_RANK), str(rank), str(at)))

    return run


CRASH_RANK = Path(__file__).with_name("crash_rank.py")


def test_the_method_hook_wraps_only_while_a_test_sets_it(monkeypatch):
    from crash_rank import CrashAt, crash_hook

    from xres.distributed import share

    method = object()
    assert distributed.with_test_hook(method, 1) is method  # production: unchanged
    monkeypatch.setattr(share, "method_hook", lambda m, rank: ("wrapped", m, rank))
    assert distributed.with_test_hook(method, 1) == ("wrapped", method, 1)
    monkeypatch.setattr(share, "method_hook", crash_hook(rank=1, at=2))

    class Method:
        name = "m"

        def match(self, *args):
            return "matches"

    assert distributed.with_test_hook(Method, 0) is Method  # another rank: unchanged
    crashing = distributed.with_test_hook(Method(), 1)
    assert isinstance(crashing, CrashAt)

    def leave(code):
        raise SystemExit(code)

    monkeypatch.setattr(os, "_exit", leave)
    assert crashing.match() == "matches"
    with pytest.raises(SystemExit, match="3"):
        crashing.match()


def test_production_code_reads_no_crash_switch():
    sources = Path(distributed.__file__).parents[1].rglob("*.py")  # all of xres
    assert not [p.name for p in sources if "XRES_TEST_CRASH" in p.read_text()]


@pytest.mark.slow
def test_killed_rank_then_rerun_completes(tmp_path, data, crashing_torchrun):
    base, reference = data
    args = sweep_args(base / "syn", tmp_path / "runs", "k", "--run-name")
    folder = tmp_path / "runs" / "k"
    crashed = crashing_torchrun(2, args, cwd=tmp_path, rank=1, at=2)  # rank 1, 2nd job
    assert crashed.returncode != 0
    assert "exitcode  : 3" in crashed.stderr
    with RunStore.open(folder) as store:
        assert store.rows() == []  # nothing merged yet: all in shards
    shards = distributed.shard_paths(folder)
    assert [p.parent.name for p in shards] == ["rank-00000", "rank-00001"]
    kept = []
    for path in shards:
        with RunStore.open(path) as shard:
            kept += [(r.resolution, r.pair) for r in shard.rows()]
    assert len(kept) == len(set(kept)) < N_ROWS
    with RunStore.open(shards[1]) as shard:
        assert len(shard.rows()) == 1  # rank 1 stored its 1st job only
    again = torchrun(2, args, cwd=tmp_path)
    assert f"merged {len(kept)} row(s) from the shards" in again.stderr
    assert f"resuming: {len(kept)} row(s) stored" in again.stderr
    check_group_run(again, folder, reference, 2)


@pytest.mark.slow
def test_group_inloc_sweep_equals_single_process(tmp_path):
    """InLoc: (resolution, query) jobs shared by 2 ranks, scored by rank 0 after the merge."""
    from xres.data.inloc_synth import make_inloc_scene
    from xres.eval import inloc_sweep

    scene = make_inloc_scene(
        tmp_path / "scene",
        seed=1,
        size=(160, 120),
        yaw_step=90,
        queries_per_floor=2,
        shortlist_size=4,
        distractors=1,
    )
    args = [
        "sweep",
        "--dataset",
        "inloc",
        "--root",
        str(scene.root),
        "--shortlist",
        str(scene.shortlist),
        "--gt",
        str(scene.gt),
        "--method",
        "sift",
        "--top",
        "500",
        "--resolutions",
        "128,160",
        "--runs-dir",
        str(tmp_path / "runs"),
    ]
    single = CliRunner().invoke(cli, [*args, "--run", "one"])
    assert single.exit_code == 0, single.output
    group = torchrun(2, [*args, "--run-name", "two"], cwd=tmp_path)
    assert group.returncode == 0, group.stderr[-3000:]
    assert "InLoc (2 ranks): 8/8" in group.stderr

    def rows(name):
        with RunStore.open(tmp_path / "runs" / name) as store:
            return [
                (
                    r.resolution,
                    r.query,
                    r.status,
                    r.top1,
                    [(c.name, c.n_matches, c.n_lifted) for c in r.cutouts],
                )
                for r in inloc_sweep.read_rows(store)
            ]

    assert rows("two") == rows("one") and len(rows("two")) == 8
    table = [line for line in group.stdout.splitlines() if line.strip().startswith("1")]
    assert table == [
        line for line in single.stdout.splitlines() if line.strip().startswith("1")
    ]  # same scores per X
