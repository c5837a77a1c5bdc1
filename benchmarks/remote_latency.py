"""Remote serving round trip: mutual TLS vs plain TCP (both loopback) vs the server's own compute, and the time to
the first chunk after a server restart. Ratios, measured in one run.

Two ``lerobot-temporalflow-serve`` processes run side by side on the same checkpoint (history_mode=queries with
t-15/t-8, the toy robot's contract of lerobot_temporalflow.inference.loopback): one on ``tcp/127.0.0.1``, one on
``tls/127.0.0.1`` with mutual TLS (certificates from ``lerobot_temporalflow.inference.certs``). The robot side is
``temporalflow_remote``'s engine, streaming the same episode at 5 Hz. Episodes alternate TCP, TLS, TCP, TLS ... so a
drifting machine load falls on both alike. Measured per chunk:

  round trip   ``RemoteClient.infer`` on the robot side: encode, send (two 60x80 history frames + the current
               images, raw), the server's predict, reply, decode
  worker       the server's own time on the chunk (LeRobot's ``server_durations["worker"]``)
  local        ``PolicyRunner.predict`` in this process on the same observations (what the server computes)

Each round runs a TCP episode, a TLS episode and the local predicts, so the three see the same load. Then the
TCP server is stopped and started again: the time to its "Policy server ready", to admission, and to the
first chunk, next to the same for the first start.

    python benchmarks/remote_latency.py --model-size tiny
    python benchmarks/remote_latency.py --model-size small --episodes 4

Needs the plugin installed (it builds the toy dataset of lerobot_temporalflow.data.synthetic) and nothing else:
CPU, loopback, offline.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def median_ms(xs) -> float:
    return 1000 * statistics.median(xs)


def episode(endpoint: str, tls, frames, warmup: int) -> tuple[list[float], list[float]]:
    """One episode through the engine; the round trip of every chunk after the first `warmup`, and the server's own
    time on it (LeRobot's server_durations: the policy worker)."""
    from lerobot_temporalflow.inference.loopback import engine_for, run_episode

    engine = engine_for(endpoint, tls)
    times, server, infer = [], [], engine.client.infer

    def timed(request, **kwargs):
        t0 = time.perf_counter()
        out = infer(request, **kwargs)
        times.append(time.perf_counter() - t0)
        server.append(out.server_durations.get("worker", float("nan")))
        return out

    engine.client.infer = timed
    try:
        run_episode(engine, frames)
    finally:
        engine.stop()
    if engine.failed:
        raise RuntimeError(engine.failure_traceback)
    return times[warmup:], server[warmup:]


def restart_timings(argv, log: Path, endpoint: str, frames) -> dict[str, float]:
    """Seconds from starting the server to ready, to an admitted session, to the first chunk."""
    from lerobot_temporalflow.inference.loopback import ServerProcess, engine_for, run_episode

    t0 = time.monotonic()
    srv = ServerProcess(argv, log, endpoint).wait_ready()
    ready = time.monotonic() - t0
    try:
        engine = engine_for(endpoint, None)
        admitted = time.monotonic() - t0
        first = {}
        infer = engine.client.infer

        def mark(request, **kwargs):
            out = infer(request, **kwargs)
            first.setdefault("t", time.monotonic() - t0)
            return out

        engine.client.infer = mark
        try:
            run_episode(engine, frames[:10])
        finally:
            engine.stop()
    finally:
        srv.stop()
    return {"ready": ready, "admitted": admitted, "first chunk": first["t"]}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model-size", default="tiny", choices=["tiny", "small"])
    p.add_argument("--episodes", type=int, default=4, help="episodes per transport (alternating)")
    p.add_argument("--ticks", type=int, default=80, help="control ticks per episode (5 Hz)")
    p.add_argument("--warmup", type=int, default=1, help="chunks per episode left out of the timing")
    a = p.parse_args(argv)

    from lerobot.inference import ObservationSnapshot

    from lerobot_temporalflow.inference import certs
    from lerobot_temporalflow.data.synthetic import make_toy_dataset
    from lerobot_temporalflow.inference.loopback import BIN, ServerProcess, free_port, history_of, local_runner, \
        robot_tls, save_checkpoint, scene_frame, scene_steps, server_args, tls_server_args

    tmp = Path(tempfile.mkdtemp(prefix="remote_latency_"))
    ds = make_toy_dataset(tmp / "ds")
    ckpt = save_checkpoint(ds.meta, tmp / "ckpt", model_size=a.model_size)
    lab = tmp / "certs"
    certs.make_lab(lab, ["127.0.0.1"], ["robot"])
    frames = [scene_frame(s) for s in scene_steps(a.ticks)]

    runner = local_runner(ckpt)

    def local_predicts(k: int) -> list[float]:
        out = []
        for tick in range(0, a.ticks, 8):
            snap = ObservationSnapshot({**frames[tick], **history_of(frames, tick, (15, 8))}, 0.0, "push the square",
                                       observation_id=f"l{k}-{tick}")
            t1 = time.perf_counter()
            runner.predict(snap)
            out.append(time.perf_counter() - t1)
        return out[a.warmup:]

    tcp_port, tls_port = free_port(), free_port()
    tcp_argv = [str(BIN / "lerobot-temporalflow-serve"), *server_args(ckpt, tcp_port)]
    tls_argv = [str(BIN / "lerobot-temporalflow-serve"), *tls_server_args(ckpt, lab, tls_port)]
    t0 = time.monotonic()
    tcp = ServerProcess(tcp_argv, tmp / "tcp.log", f"tcp/127.0.0.1:{tcp_port}")
    tls = ServerProcess(tls_argv, tmp / "tls.log", f"tls/127.0.0.1:{tls_port}")
    try:
        tcp.wait_ready()
        tls.wait_ready()
        first_start = time.monotonic() - t0
        rtt, worker, local = {"tcp": [], "tls": []}, {"tcp": [], "tls": []}, []
        for k in range(a.episodes):  # interleaved: a drifting load falls on all three alike
            for name, srv, tls_files in (("tcp", tcp, None), ("tls", tls, robot_tls(lab))):
                times, server = episode(srv.endpoint, tls_files, frames, a.warmup)
                rtt[name] += times
                worker[name] += server
            local += local_predicts(k)
            print(f"round {k + 1}/{a.episodes}: tcp {median_ms(rtt['tcp']):.1f} ms, tls {median_ms(rtt['tls']):.1f} "
                  f"ms, local {median_ms(local):.1f} ms (running medians)", flush=True)
    finally:
        tls.stop()
        tcp.stop()

    restart = restart_timings(tcp_argv, tmp / "restart.log", f"tcp/127.0.0.1:{tcp_port}", frames)

    m = {k: median_ms(v) for k, v in rtt.items()}
    m["local"] = median_ms(local)
    print(f"\nremote round trip, model_size={a.model_size}, {len(rtt['tcp'])}/{len(rtt['tls'])} chunks (tcp/tls), "
          f"{len(local)} local predicts; medians:")
    print("| path | median ms | vs local | vs tcp |\n| --- | --- | --- | --- |")
    print(f"| local PolicyRunner.predict | {m['local']:.1f} | 1.00 | {m['local'] / m['tcp']:.2f} |")
    print(f"| tcp/127.0.0.1 round trip | {m['tcp']:.1f} | {m['tcp'] / m['local']:.2f} | 1.00 |")
    print(f"| tls/127.0.0.1 (mutual) round trip | {m['tls']:.1f} | {m['tls'] / m['local']:.2f} | "
          f"{m['tls'] / m['tcp']:.2f} |")
    print(f"\nTLS / TCP round trip: {m['tls'] / m['tcp']:.3f}   (TLS - TCP: {m['tls'] - m['tcp']:+.1f} ms per chunk)")
    w = {k: median_ms(v) for k, v in worker.items()}
    print(f"the server's own time per chunk (policy worker): tcp {w['tcp']:.1f} ms, tls {w['tls']:.1f} ms; transport "
          f"(round trip - worker): tcp {m['tcp'] - w['tcp']:.1f} ms, tls {m['tls'] - w['tls']:.1f} ms")
    print(f"server restart (tcp): ready {restart['ready']:.1f} s, admitted {restart['admitted']:.1f} s, first chunk "
          f"{restart['first chunk']:.1f} s after the start (both servers' first start, side by side: "
          f"{first_start:.1f} s to ready)")


if __name__ == "__main__":
    main()
