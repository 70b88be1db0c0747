"""Reconstruction on Dask: a 2-worker LocalCluster on the loopback interface (shared by the
module), a TLS cluster on loopback with certificates made here, and batches.

Tolerance: the last float32 bits. A chunk's fit is a function of its own inputs (the workers run
1 torch thread like the tests), but the fused kernels' vectorised loops round a little
differently from their scalar fallback, and which one runs depends on where the arrays lie in
memory (docs/distributed.md): the same chunk fitted twice in one process can differ by ~1e-7."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_reconstruct import RESOLUTION, _capture, _uniform_sample

from pipeline.errors import CancelledError, ClusterError

MAP_FIELDS = ("normal", "tangent", "alpha_x", "alpha_y", "rho_d", "rho_s", "residual", "flags", "mask")
EXACT_FIELDS = ("flags", "mask")
# seen: 1.5e-7 relative (one float32 ulp in alpha_x of 2 of 36 texels) and, in a fresh-clone
# CI run, 1.4e-6 in a tangent component of 0.032 (the LM's next steps carry an ulp along); a
# texel whose fit ended in another local minimum would be far outside this
RTOL, ATOL = 1e-4, 1e-5
CHUNK = 12  # the chunking of plain_maps: 3 chunks of the 36-pixel session


def assert_same_maps(a: Path, b: Path) -> None:
    from pipeline.maps.svbrdf import load_maps

    ma, mb = load_maps(a), load_maps(b)
    for name in MAP_FIELDS:
        va, vb = np.asarray(getattr(ma, name)), np.asarray(getattr(mb, name))
        if name in EXACT_FIELDS:
            np.testing.assert_array_equal(va, vb, err_msg=name)
        else:
            np.testing.assert_allclose(va, vb, rtol=RTOL, atol=ATOL, err_msg=name)


@pytest.fixture(scope="module")
def patterns_session(tmp_path_factory, mini_rig):
    """test_reconstruct's 36-pixel mini session."""
    return _capture(tmp_path_factory.mktemp("dist") / "session", mini_rig, _uniform_sample(RESOLUTION))


@pytest.fixture(scope="module")
def plain_maps(patterns_session, tmp_path_factory):
    """The single-process reconstruction everything here is compared with."""
    from pipeline.reconstruct import reconstruct_session

    return (reconstruct_session(patterns_session, tmp_path_factory.mktemp("plain") / "maps",
                                chunk_pixels=CHUNK),)


@pytest.fixture(scope="module")
def cluster():
    from pipeline.distributed import ClusterOptions, open_cluster

    with open_cluster(ClusterOptions(workers=2, threads=1)) as c:
        yield c


def test_local_cluster_listens_on_loopback_only(cluster):
    info = cluster.client.scheduler_info()
    assert cluster.address.startswith("tcp://127.0.0.1:")
    assert len(info["workers"]) == 2 and len(cluster.workers_at_start) == 2
    for address, worker in info["workers"].items():
        assert address.startswith("tcp://127.0.0.1:"), address
        assert worker["nanny"].startswith("tcp://127.0.0.1:"), worker["nanny"]
    link = cluster.dashboard_link
    assert link is None or link.startswith("http://127.0.0.1:")
    assert ":8787/" not in (link or "")  # a free port, not Dask's fixed one


def test_distributed_maps_equal_the_single_process_ones(cluster, patterns_session, plain_maps, tmp_path):
    from pipeline.distributed import DaskRunner
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import reconstruct_session

    runner = DaskRunner(cluster)
    out = reconstruct_session(patterns_session, tmp_path / "maps", chunk_pixels=CHUNK, runner=runner)
    assert_same_maps(out, plain_maps[0])
    assert runner.stats.chunks == 3 and len(runner.stats.worker_seconds) == 3
    # measurements, positions and the capture's weights (float32 per measurement), nothing else
    assert runner.stats.bytes_in == 36 * 16 * 3 * 4 + 36 * 3 * 8 + 36 * 16 * 4
    assert load_maps(out).metadata["device"].startswith("dask (local Dask cluster, 2 worker processes")
    assert not (out / ".partial").exists()


def test_workers_keep_freed_memory_as_the_lumistage_process_does(cluster, patterns_session, tmp_path):
    """A worker process without the allocator thresholds fitted each chunk 1.5-1.7x slower than
    the single process (a nanny even starts it with MALLOC_TRIM_THRESHOLD_=64 KiB): the spec
    plugin applies them on every worker."""
    import sys

    from pipeline.allocator import freed_memory_kept
    from pipeline.distributed import DaskRunner
    from pipeline.reconstruct import reconstruct_session

    reconstruct_session(patterns_session, tmp_path / "maps", chunk_pixels=CHUNK, runner=DaskRunner(cluster))
    kept = cluster.client.run(freed_memory_kept)
    assert len(kept) == 2
    assert all(kept.values()) == sys.platform.startswith("linux"), kept


def test_distributed_run_cancelled_then_resumed(cluster, patterns_session, plain_maps, tmp_path):
    """The client saves each returned chunk: a cancelled distributed run resumes, on the cluster
    or here, from the chunks saved, exactly as a single-process one."""
    from pipeline.distributed import DaskRunner
    from pipeline.reconstruct import reconstruct_steps

    out = tmp_path / "maps"
    stop = {"now": False}
    with pytest.raises(CancelledError):
        for ev in reconstruct_steps(patterns_session, out, chunk_pixels=CHUNK, runner=DaskRunner(cluster),
                                    cancel=lambda: stop["now"]):
            stop["now"] = stop["now"] or (ev.stage == "fit" and ev.done > 0)
    saved = sorted((out / ".partial").glob("chunk_*.npz"))
    assert 1 <= len(saved) < 3 and not (out / "maps.json").exists()
    runner = DaskRunner(cluster)
    events = list(reconstruct_steps(patterns_session, out, chunk_pixels=CHUNK, runner=runner))
    assert events[0].message.startswith(f"resuming: {12 * len(saved)} of 36")
    assert runner.stats.chunks == 3 - len(saved)
    assert_same_maps(out, plain_maps[0])


def test_batch_completes_the_good_sessions_and_names_the_corrupt_one(cluster, patterns_session, plain_maps,
                                                                      tmp_path):
    from app.cli.cmd_batch import summary_table
    from pipeline.batch import REPORT_NAME, BatchOptions, batch_reconstruct_steps, is_complete
    from pipeline.distributed import DaskRunner

    good = tmp_path / "good"
    shutil.copytree(patterns_session, good)
    bad = tmp_path / "corrupt"
    shutil.copytree(patterns_session, bad)
    (bad / "manifest.json").write_text('{"format": "lumistage-session", "version": ', encoding="utf-8")
    root = tmp_path / "library"
    opts = BatchOptions(chunk_pixels=CHUNK)
    events = list(batch_reconstruct_steps([bad, good], root, opts, DaskRunner(cluster)))
    summary = events[-1]
    assert summary.stage == "summary"
    status = {Path(o.session).name: o for o in summary.outcomes}
    assert status["good"].status == "done" and status["good"].pixels == 36
    assert status["corrupt"].status == "failed" and "manifest.json" in status["corrupt"].error
    assert any(e.stage == "failed" and e.name == "corrupt" for e in events)
    fits = [e for e in events if e.stage == "fit"]
    assert fits and all(0.0 <= e.overall <= 1.0 for e in fits) and fits[-1].eta_s is not None
    assert_same_maps(root / "good", plain_maps[0])
    report = json.loads((root / REPORT_NAME).read_text(encoding="utf-8"))
    assert report["counts"] == {"done": 1, "skipped": 0, "failed": 1, "not run": 0}
    assert "corrupt" in summary_table(summary.outcomes)
    # a rerun skips the complete session and tries the bad one again
    again = list(batch_reconstruct_steps([bad, good], root, opts, DaskRunner(cluster)))
    assert [o.status for o in again[-1].outcomes] == ["failed", "skipped"]
    # other options are not complete: --decode luminance redoes it
    assert is_complete(good, root / "good", opts)
    assert not is_complete(good, root / "good", BatchOptions(decode="luminance"))


def test_cli_reconstruct_and_batch_on_a_scheduler(cluster, patterns_session, plain_maps, tmp_path, capsys):
    """``lumistage reconstruct --scheduler`` and ``lumistage batch reconstruct`` (here on the
    module's cluster by its address; --workers starts one like the fixture's)."""
    from app.cli.main import main

    out = tmp_path / "maps"
    assert main(["reconstruct", str(patterns_session), "--out", str(out), "--scheduler", cluster.address,
                 "--chunk", str(CHUNK)]) == 0
    printed = capsys.readouterr().out
    assert f"Dask cluster at {cluster.address}: 2 workers" in printed
    assert "confidence (medians): normal ±" in printed  # what the maps' confidence says, in one line
    assert_same_maps(out, plain_maps[0])
    missing = tmp_path / "no-such-session"
    code = main(["batch", "reconstruct", str(patterns_session), str(missing), "--out-root",
                 str(tmp_path / "lib"), "--scheduler", cluster.address, "--chunk", str(CHUNK)])
    cap = capsys.readouterr()
    assert code == 1 and "1 of 2 sessions failed" in cap.err and "no-such-session" in cap.err
    lines = cap.out.splitlines()
    table = lines[next(i for i, line in enumerate(lines) if line.split()[:2] == ["session", "status"]):]
    assert "overall" in cap.out and "ETA" in cap.out
    assert [line.split()[1] for line in table[1:3]] == ["done", "failed"]
    assert_same_maps(tmp_path / "lib" / patterns_session.name, plain_maps[0])
    assert main(["reconstruct", str(patterns_session), "--out", str(out), "--tls-cert", __file__]) == 1
    assert "need --workers or --scheduler" in capsys.readouterr().err


def test_a_worker_killed_midway_and_the_run_still_completes(cluster, patterns_session, plain_maps, tmp_path):
    """Kill the process of a worker that is fitting a chunk once the first chunk is back: Dask
    runs that chunk again elsewhere and the maps are those of the single-process run."""
    from pipeline.distributed import DaskRunner
    from pipeline.reconstruct import reconstruct_steps

    client = cluster.client
    before = set(client.scheduler_info()["workers"])
    killed = []
    runner = DaskRunner(cluster)
    out = tmp_path / "maps"
    for ev in reconstruct_steps(patterns_session, out, chunk_pixels=CHUNK, runner=runner):
        if ev.stage == "fit" and ev.done > 0 and not killed:
            busy = [w for w, keys in client.processing().items() if keys]
            assert busy, "no chunk left in flight to kill a worker under"
            killed.append(busy[0])
            pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
            os.kill(pid, signal.SIGKILL)  # as the OOM killer or a pulled plug would
    assert killed and killed[0] in before
    assert killed[0] not in client.scheduler_info()["workers"]  # it is gone (its nanny starts another)
    assert runner.stats.chunks == 3
    assert_same_maps(out, plain_maps[0])


def test_cluster_options_are_checked():
    from pipeline.distributed import ClusterOptions

    bad = [ClusterOptions(), ClusterOptions(workers=2, scheduler="tls://h:1"), ClusterOptions(workers=0),
           ClusterOptions(scheduler="h:8786"), ClusterOptions(scheduler="udp://h:1"),
           ClusterOptions(scheduler="tcp://h:1", tls_ca_file=__file__),
           ClusterOptions(workers=1, tls_ca_file=__file__),
           ClusterOptions(scheduler="tls://h:1", tls_cert=__file__),
           ClusterOptions(scheduler="tls://h:1", tls_ca_file="/nonexistent/ca.pem")]
    for opts in bad:
        with pytest.raises(ClusterError):
            opts.check()
    ClusterOptions(scheduler="tls://h:1", tls_ca_file=__file__, tls_cert=__file__, tls_key=__file__).check()


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _make_certificates(folder: Path, name: str) -> dict[str, str]:
    """A CA and one certificate it signs for 127.0.0.1 (EC P-256: fast to make)."""
    folder.mkdir()
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2", "-subj",
             f"/CN={name} test CA", cwd=folder)
    _openssl("req", *ec, "-keyout", "node.key", "-out", "node.csr", "-subj", "/CN=127.0.0.1", cwd=folder)
    (folder / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1\n", encoding="utf-8")
    _openssl("x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", "node.pem", "-days", "2", "-extfile", "ext.cnf", cwd=folder)
    return {k: str(folder / f) for k, f in (("ca", "ca.pem"), ("cert", "node.pem"), ("key", "node.key"))}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_tls_cluster_on_loopback_with_self_made_certificates(patterns_session, plain_maps, tmp_path):
    """A scheduler that requires TLS: reached with the CA, certificate and key, it reconstructs;
    over plain tcp, or with a certificate of another CA, it cannot be reached."""
    from distributed import LocalCluster
    from distributed.security import Security

    from pipeline.distributed import ClusterOptions, DaskRunner, open_cluster
    from pipeline.reconstruct import reconstruct_session

    lab = _make_certificates(tmp_path / "lab", "lab")
    other = _make_certificates(tmp_path / "other", "other")
    sec = Security(tls_ca_file=lab["ca"], tls_scheduler_cert=lab["cert"], tls_scheduler_key=lab["key"],
                   tls_worker_cert=lab["cert"], tls_worker_key=lab["key"], tls_client_cert=lab["cert"],
                   tls_client_key=lab["key"], require_encryption=True)
    # worker threads in this process (fast to start); the scheduler and worker still talk TLS
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tls", host="127.0.0.1",
                      security=sec, dashboard_address="127.0.0.1:0") as remote:
        address = remote.scheduler_address
        assert address.startswith("tls://127.0.0.1:")
        opts = ClusterOptions(scheduler=address, tls_ca_file=lab["ca"], tls_cert=lab["cert"],
                              tls_key=lab["key"], threads=1)
        with open_cluster(opts) as c:
            out = reconstruct_session(patterns_session, tmp_path / "maps", chunk_pixels=CHUNK,
                                      runner=DaskRunner(c))
        assert_same_maps(out, plain_maps[0])
        refused = [ClusterOptions(scheduler=address.replace("tls://", "tcp://"), connect_timeout_s=3),
                   ClusterOptions(scheduler=address, tls_ca_file=other["ca"], tls_cert=other["cert"],
                                  tls_key=other["key"], connect_timeout_s=3)]
        for bad in refused:
            with pytest.raises(ClusterError, match="could not reach the Dask scheduler"), open_cluster(bad):
                pass


def test_studio_reconstructs_on_the_cluster_of_its_settings(qtbot, tmp_path, monkeypatch, patterns_session,
                                                            plain_maps):
    """The Reconstruct panel takes the cluster address from the settings, fits there and links
    the scheduler's dashboard (an in-process cluster on loopback: fast to start)."""
    from distributed import LocalCluster

    from app.studio.main_window import MainWindow
    from app.studio.session_state import Step, StepState
    from app.studio.settings import Settings

    monkeypatch.setenv("LUMISTAGE_SETTINGS", str(tmp_path / "settings.ini"))
    monkeypatch.setenv("LUMISTAGE_LOG_DIR", str(tmp_path / "logs"))
    session = tmp_path / "session"
    shutil.copytree(patterns_session, session)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp", host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as local:
        settings = Settings()
        settings.set("cluster_address", local.scheduler_address)
        w = MainWindow(settings=settings, connect_virtual=False, install_hooks=False)
        qtbot.addWidget(w)
        panel = w.panels[Step.RECONSTRUCT]
        assert panel.cluster_edit.text() == local.scheduler_address
        w.state.set_session(session)
        panel.start()
        qtbot.waitUntil(lambda: w.state.step_state(Step.RECONSTRUCT) == StepState.DONE, timeout=120_000)
        assert 'href="http://127.0.0.1:' in panel.dashboard.text()
        # the studio's chunks are 2,048 pixels (one chunk here), plain_maps' 12: float32 sums in
        # another order (decode batch, LM stops), so equal to 1e-4 only
        from pipeline.maps.svbrdf import load_maps

        got, ref = load_maps(session / "maps"), load_maps(plain_maps[0])
        for name in ("normal", "rho_d", "rho_s", "alpha_x", "alpha_y"):
            np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=1e-4, atol=1e-5,
                                       err_msg=name)
        w.close()
