#!/usr/bin/env python3
"""Peer benchmark: DeepMind Reverb (dm-reverb 0.14.0) as the replay service, at its best.

What it measures
    The same experiment as this project's
        target/release/replay bench --transport grpc --actors 4 --seconds 6 --json
    (replay/src/bench.rs): a 50,000-item FIFO table with uniform sampling on localhost, 4
    actors inserting one item per transition as fast as they can, one learner sampling
    batches of 64. Per transition the actors send numpy arrays totalling `--bytes` bytes
    (default 27,195: `transition_bytes_full` of our report at its default `--leaves 300`,
    i.e. the observation stack of 2 octree frames plus the next frame, each 300 u16 keys,
    300 x 7 f32 features and 10 f32 proprioception values, plus action, reward and flags);
    each actor cycles through a seeded pool of 2 episodes x 100 steps, as ours does.
    Reported like ours:
      inserts_per_sec   items the server completed over the whole run (its insert counter),
      batches_per_sec   batches of `--batch` the learner took during the first half of the run,
                        sampling as fast as it can,
      sample_p50/p99_ms latency of getting one batch during the second half, while the learner
                        spends `--learner-step-ms` (3 ms, as ours) per simulated gradient step
                        (CPU-bound, with the GIL released, like a real TF/torch step).
    "At its best": before the measured run it tries, for `--calib-seconds` each, every writer
    API (trajectory_writer, structured_writer, legacy writer, client.insert; 4 writer threads,
    highest insert rate wins), every sampler (client.sample, TrajectoryDataset, and
    TimestepDataset where the items are timestep sequences, each dataset with
    .batch(64).prefetch(4); most batches/s wins), then writer threads against writer
    processes (multiprocessing, spawn), each with the learner sampling beside them (the GIL
    couples them): the larger inserts/s x batches/s wins and its writers go on into the run.
    The JSON line says which (`writer_api`, `sampler_api`, `writers`) with every candidate's
    rates (`calibration`); --writer-api/--sampler-api/--writers skip the trials (about 25 s).
    The server runs in its own process (`--server process`, the default) so that the learner,
    like ours, goes through gRPC; `--server inprocess` lets Reverb's sampler read the table
    directly.

Compared with
    target/release/replay bench --transport grpc --actors 4 --seconds 6 --json
    (run them alternately on the same machine and compare medians; note that ours also
    de-duplicates frames on the wire, `transition_bytes_wire`, which Reverb items of whole
    transitions do not).

Install (once; no downloads at run time)
    scripts/bench_peers_install.sh     # creates .bench/reverb (dm-reverb 0.14.0,
                                       # tensorflow-cpu 2.15.0, numpy<2)

Run
    .bench/reverb/bin/python scripts/reverb_bench.py [--seconds 6] [--actors 4] [--batch 64]
        [--bytes 27195] [--writer-api auto] [--sampler-api auto] [--writers auto]

Prints one JSON line on stdout (diagnostics go to stderr).
"""
import argparse
import hashlib
import json
import multiprocessing as mp
import os
import sys
import threading
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

TABLE = "replay"
CAPACITY = 50_000
EPISODE_LEN = 100
# Per transition besides the features (f32): keys (u16, 3 frames x leaves), action (5 f32),
# reward (f32), flags (bool: terminated, truncated, then padding to the exact byte count),
# meta (3 i64: actor, episode, step).
ACTION_DIM = 5
WRITER_APIS = ("trajectory", "structured", "legacy", "insert")
SAMPLER_APIS = ("trajectory_dataset", "timestep_dataset", "client_sample")
# Items a writer may have in flight (the legacy writer's default).
IN_FLIGHT = 25


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def fixed_bytes(leaves):
    return 2 * 3 * leaves + 4 * ACTION_DIM + 4 + 2 + 8 * 3


def make_pool(seed, actor, leaves, nbytes):
    """2 episodes of one actor's transitions: a dict of numpy arrays of `nbytes` in all."""
    import numpy as np

    # The features fill what is left; the flags take the remainder of 4 (padding).
    n_feat, pad = divmod(nbytes - fixed_bytes(leaves), 4)
    if n_feat < 1:
        raise SystemExit(f"--bytes {nbytes} is below the fixed part ({fixed_bytes(leaves)} B)")
    rng = np.random.default_rng([seed, actor])
    pool = []
    for i in range(2 * EPISODE_LEN):
        step = i % EPISODE_LEN
        keys = np.sort(rng.choice(4096, size=(3, leaves), replace=True), axis=1)
        pool.append({
            "features": rng.uniform(-1, 1, n_feat).astype(np.float32),
            "keys": keys.astype(np.uint16).reshape(-1),
            "action": rng.uniform(-1, 1, ACTION_DIM).astype(np.float32),
            "reward": np.float32(rng.uniform(-1, 1)),
            "flags": np.array([False, step == EPISODE_LEN - 1] + [False] * pad),
            "meta": np.array([actor, i // EPISODE_LEN, step], dtype=np.int64),
        })
    return pool


def payload_bytes(item):
    return sum(v.nbytes for v in item.values())


class Writer:
    """One actor's connection with one writer API: `put(item)` inserts one item."""

    def __init__(self, reverb, client, api, example):
        import tree

        self.api, self.client = api, client
        if api == "trajectory":
            self.w = client.trajectory_writer(num_keep_alive_refs=1, validate_items=False)
            self.flat = None
        elif api == "structured":
            step = tree.map_structure(lambda _: None, example)
            pattern = reverb.structured_writer.pattern_from_transform(
                step, lambda ref: tree.map_structure(lambda r: r[-1], ref))
            config = reverb.structured_writer.create_config(pattern, TABLE)
            self.w = client.structured_writer([config])
        elif api == "legacy":
            self.w = client.writer(max_sequence_length=1, chunk_length=1,
                                   max_in_flight_items=IN_FLIGHT)
        elif api != "insert":
            raise ValueError(api)
        self.tree = tree

    def put(self, item):
        api = self.api
        if api == "trajectory":
            w = self.w
            w.append(item)
            if self.flat is None:
                # The columns' histories, in the structure of the item (persistent objects).
                self.flat = self.tree.flatten(w.history)
            # A flat list of columns (the table has no signature to unflatten into).
            w.create_item(TABLE, 1.0, [h[-1] for h in self.flat])
            w.flush(block_until_num_items=IN_FLIGHT)
        elif api == "structured":
            self.w.append(item)
            self.w.flush(block_until_num_items=IN_FLIGHT)
        elif api == "legacy":
            self.w.append(item)
            self.w.create_item(TABLE, 1, 1.0)
        else:
            self.client.insert(item, {TABLE: 1.0})

    def close(self):
        if self.api != "insert":
            self.w.flush()
        if self.api in ("trajectory", "legacy"):
            self.w.close()


def writer_loop(address, api, actor, seed, leaves, nbytes, ready, go, stop, errors):
    """One actor: inserts its pool's transitions (fresh episode ids each cycle) until `stop`."""
    try:
        import numpy as np
        import reverb

        pool = make_pool(seed, actor, leaves, nbytes)
        client = reverb.Client(address)
        w = Writer(reverb, client, api, pool[0])
        ready.set()
        go.wait()
        cycle = 0
        while not stop.is_set():
            for i, t in enumerate(pool):
                t = dict(t)
                t["meta"] = np.array([actor, cycle * 2 + i // EPISODE_LEN, i % EPISODE_LEN],
                                     dtype=np.int64)
                w.put(t)
                if i % 16 == 15 and stop.is_set():
                    break
            cycle += 1
        w.close()
    except Exception as e:  # reported by the parent
        errors.put(f"writer {actor} ({api}): {type(e).__name__}: {e}")
        ready.set()


def inserted(client):
    info = client.server_info()[TABLE]
    return info.rate_limiter_info.insert_stats.completed


class Writers:
    """`n` actors with one API, as threads of this process or as spawned processes."""

    def __init__(self, address, api, n, mode, seed, leaves, nbytes):
        self.mode = mode
        if mode == "threads":
            import queue

            ctx_event, self.errors = threading.Event, queue.Queue()
            start = lambda f, a: threading.Thread(target=f, args=a, daemon=True)
        else:
            ctx = mp.get_context("spawn")
            ctx_event, self.errors = ctx.Event, ctx.Queue()
            start = lambda f, a: ctx.Process(target=f, args=a, daemon=True)
        self.go, self.stop = ctx_event(), ctx_event()
        self.ready = [ctx_event() for _ in range(n)]
        self.workers = [
            start(writer_loop, (address, api, a, seed, leaves, nbytes, self.ready[a], self.go,
                                self.stop, self.errors))
            for a in range(n)
        ]
        for w in self.workers:
            w.start()
        for r, w in zip(self.ready, self.workers):
            while not r.wait(0.5):
                self.check()
                if not w.is_alive():
                    raise RuntimeError(f"a writer ({mode}) ended before it was ready")
        self.check()
        self.go.set()

    def check(self):
        if not self.errors.empty():
            raise RuntimeError(self.errors.get())

    def close(self):
        self.stop.set()
        for w in self.workers:
            w.join(timeout=60)
        self.check()


def writer_rate(client, writers, seconds):
    n0, t0 = inserted(client), time.perf_counter()
    time.sleep(seconds)
    writers.check()
    return (inserted(client) - n0) / (time.perf_counter() - t0)


_BUF = os.urandom(1 << 14)


def busy(ms):
    """CPU-bound for `ms` with the GIL released (hashlib drops it on large buffers)."""
    end = time.perf_counter() + ms / 1e3
    while time.perf_counter() < end:
        hashlib.sha256(_BUF)


class NotApplicable(Exception):
    pass


class Sampler:
    """`next()` returns one batch of `batch` items through one sampler API."""

    def __init__(self, reverb, client, address, api, batch):
        self.api, self.client, self.batch = api, client, batch
        if api == "client_sample":
            return
        import tensorflow as tf
        import tree

        example = next(client.sample(TABLE, 1, emit_timesteps=False)).data
        dtypes = tree.map_structure(lambda x: tf.as_dtype(x.dtype), example)
        if api == "trajectory_dataset":
            shapes = tree.map_structure(lambda x: tf.TensorShape(x.shape), example)
            ds = reverb.TrajectoryDataset(
                address, TABLE, dtypes, shapes,
                max_in_flight_samples_per_worker=2 * batch)
        elif api == "timestep_dataset":
            # Timesteps: items are sequences; shapes without the time dimension.
            if any(x.ndim == 0 or x.shape[0] != 1 for x in tree.flatten(example)):
                raise NotApplicable("the writer's items are single squeezed steps, not "
                                    "sequences of timesteps")
            shapes = tree.map_structure(lambda x: tf.TensorShape(x.shape[1:]), example)
            ds = reverb.TimestepDataset(
                address, TABLE, dtypes, shapes,
                max_in_flight_samples_per_worker=2 * batch)
        else:
            raise ValueError(api)
        ds = ds.batch(batch, drop_remainder=True).prefetch(4)
        self.it = iter(ds)
        self.tree = tree

    def next(self):
        if self.api == "client_sample":
            b = list(self.client.sample(TABLE, num_samples=self.batch, emit_timesteps=False))
            assert len(b) == self.batch
            return b
        s = next(self.it)
        # As numpy arrays, the learner's view (zero-copy for CPU tensors).
        return self.tree.map_structure(lambda t: t.numpy(), s.data)

    def close(self):
        self.it = None


def sampler_rate(sampler, seconds):
    sampler.next()  # warm-up (dataset graph, first stream)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        sampler.next()
        n += 1
    return n / (time.perf_counter() - t0)


def make_server(reverb, port=None):
    return reverb.Server(tables=[reverb.Table(
        name=TABLE, sampler=reverb.selectors.Uniform(), remover=reverb.selectors.Fifo(),
        max_size=CAPACITY, rate_limiter=reverb.rate_limiters.MinSize(1))], port=port)


def server_process(port_q, stop):
    """The replay server on its own (like `replay serve`): every client goes through gRPC."""
    import reverb

    server = make_server(reverb)
    port_q.put(server.port)
    stop.wait()
    server.stop()


def learner_phases(sampler, seconds, step_ms, stop, result):
    """Ours: half the run sampling as fast as it can, then paced by a gradient step."""
    try:
        sampler.next()  # waits for the table (and the dataset's warm-up)
        t0, batches = time.perf_counter(), 0
        while time.perf_counter() - t0 < seconds / 2 and not stop.is_set():
            sampler.next()
            batches += 1
        result["batches_per_sec"] = batches / (time.perf_counter() - t0)
        lat = []
        while not stop.is_set():
            t = time.perf_counter()
            sampler.next()
            lat.append((time.perf_counter() - t) * 1e3)
            busy(step_ms)
        result["lat"] = lat
    except Exception as e:
        result["error"] = f"{type(e).__name__}: {e}"


def fill(client, writers_fn, n):
    ws = writers_fn()
    while client.server_info()[TABLE].current_size < n:
        time.sleep(0.05)
        ws.check()
    ws.close()


def best(trials):
    ok = {k: v for k, v in trials.items() if isinstance(v, (int, float))}
    if not ok:
        raise SystemExit(f"every candidate failed: {trials}")
    return max(ok, key=ok.get)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--actors", type=int, default=4)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--bytes", type=int, default=27195,
                    help="bytes per transition (ours: transition_bytes_full, --leaves 300)")
    ap.add_argument("--leaves", type=int, default=300, help="octree keys per frame")
    ap.add_argument("--learner-step-ms", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--writer-api", choices=("auto",) + WRITER_APIS, default="auto")
    ap.add_argument("--sampler-api", choices=("auto",) + SAMPLER_APIS, default="auto")
    ap.add_argument("--writers", choices=("auto", "threads", "processes"), default="auto")
    ap.add_argument("--server", choices=("process", "inprocess"), default="process",
                    help="process: the server in its own process, every client over gRPC "
                         "(as ours); inprocess: in the learner's process, where Reverb's "
                         "sampler reads the table directly, without gRPC")
    ap.add_argument("--calib-seconds", type=float, default=1.0,
                    help="length of each trial of an API or writer mode")
    args = ap.parse_args()

    import importlib.metadata

    import numpy as np
    import reverb
    import tensorflow as tf

    ctx = mp.get_context("spawn")
    if args.server == "process":
        port_q, server_stop = ctx.Queue(), ctx.Event()
        server = ctx.Process(target=server_process, args=(port_q, server_stop), daemon=True)
        server.start()
        port = port_q.get(timeout=120)
    else:
        server = make_server(reverb)
        port = server.port
    address = f"localhost:{port}"
    client = reverb.Client(address)
    wargs = (args.seed, args.leaves, args.bytes)
    calib = {"writer_api": {}, "sampler_api": {}, "writers": {}}

    def writers(api, mode):
        return Writers(address, api, args.actors, mode, *wargs)

    # 1. Writer API: insert rate of `actors` writer threads (where Python's share counts most).
    apis = WRITER_APIS if args.writer_api == "auto" else (args.writer_api,)
    if len(apis) > 1:
        for api in apis:
            try:
                ws = writers(api, "threads")
                calib["writer_api"][api] = writer_rate(client, ws, args.calib_seconds)
                ws.close()
            except Exception as e:
                calib["writer_api"][api] = f"failed: {type(e).__name__}: {e}"[:300]
            log(f"writer api {api}: {calib['writer_api'][api]}")
    writer_api = best(calib["writer_api"]) if len(apis) > 1 else apis[0]

    # 2. Sampler API: batches per second from a table of the chosen writer's items
    # (their shapes), with no writer running.
    samplers = SAMPLER_APIS if args.sampler_api == "auto" else (args.sampler_api,)
    client.reset(TABLE)
    fill(client, lambda: writers(writer_api, "threads"), 2 * args.batch)
    if len(samplers) > 1:
        for api in samplers:
            try:
                s = Sampler(reverb, client, address, api, args.batch)
                calib["sampler_api"][api] = sampler_rate(s, args.calib_seconds)
                s.close()
            except NotApplicable as e:
                calib["sampler_api"][api] = f"not applicable: {e}"
            except Exception as e:
                calib["sampler_api"][api] = f"failed: {type(e).__name__}: {e}"[:300]
            log(f"sampler api {api}: {calib['sampler_api'][api]}")
    sampler_api = best(calib["sampler_api"]) if len(samplers) > 1 else samplers[0]
    sampler = Sampler(reverb, client, address, sampler_api, args.batch)

    # 3. Writer threads or processes, each with the learner sampling as fast as it can (the
    # GIL couples them): the one with the larger inserts/s x batches/s; its writers go on
    # into the measured run.
    def trial(mode):
        ws = writers(writer_api, mode)
        stop, res = threading.Event(), {}
        lt = threading.Thread(target=learner_phases,
                              args=(sampler, 2 * args.calib_seconds, 0.0, stop, res))
        lt.start()
        try:
            ins = writer_rate(client, ws, args.calib_seconds)
        finally:
            stop.set()
            lt.join()
        if "error" in res:
            ws.close()
            raise RuntimeError(res["error"])
        return ws, {"inserts_per_sec": ins, "batches_per_sec": res["batches_per_sec"]}

    if args.writers == "auto":
        ws, calib["writers"]["threads"] = trial("threads")
        ws.close()
        try:
            wp, calib["writers"]["processes"] = trial("processes")
        except Exception as e:
            wp, calib["writers"]["processes"] = None, f"failed: {type(e).__name__}: {e}"[:300]
        log(f"writers: {calib['writers']}")
        score = {k: v["inserts_per_sec"] * v["batches_per_sec"]
                 for k, v in calib["writers"].items() if isinstance(v, dict)}
        mode = best(score)
        if mode == "processes":
            ws = wp
        else:
            if wp is not None:
                wp.close()
            ws = writers(writer_api, mode)
    else:
        mode = args.writers
        ws = writers(writer_api, mode)

    # 4. The measured run, from an emptied table.
    client.reset(TABLE)
    stop, result = threading.Event(), {}
    lt = threading.Thread(target=learner_phases,
                          args=(sampler, args.seconds, args.learner_step_ms, stop, result))
    lt.start()
    n0, t0 = inserted(client), time.perf_counter()
    time.sleep(args.seconds)
    n1, elapsed = inserted(client), time.perf_counter() - t0
    stop.set()
    ws.close()
    lt.join(timeout=60)
    size = client.server_info()[TABLE].current_size
    sampler.close()
    if "error" in result:
        raise SystemExit(f"learner: {result['error']}")
    lat = result.get("lat") or [float("nan")]
    example = make_pool(args.seed, 0, args.leaves, args.bytes)[0]
    print(json.dumps({
        "peer": "reverb",
        "version": importlib.metadata.version("dm-reverb"),
        "tensorflow": tf.__version__,
        "inserts_per_sec": (n1 - n0) / elapsed,
        "batches_per_sec": result.get("batches_per_sec"),
        "sample_p50_ms": float(np.percentile(lat, 50)),
        "sample_p99_ms": float(np.percentile(lat, 99)),
        "writer_api": writer_api,
        "sampler_api": sampler_api,
        "writers": mode,
        "server": args.server,
        "transition_bytes": payload_bytes(example),
        "batch_size": args.batch,
        "learner_step_ms": args.learner_step_ms,
        "actors": args.actors,
        "seconds": elapsed,
        "replay_size": size,
        "calibration": calib,
    }), flush=True)
    if args.server == "process":
        server_stop.set()
        server.join(timeout=30)
    else:
        server.stop()


if __name__ == "__main__":
    main()
