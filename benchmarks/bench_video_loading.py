"""Video datasets: our eager loader vs TorchRL's lazy video references, load and sample time.

Writes a synthetic LeRobot v3 video dataset (AV1 mp4) with ``LeRobotWriter``. Eager:
``load_lerobot_dataset`` decodes every frame (PyAV) into uint8 ``(N, H, W, 3)``. Lazy: one
``torchrl.data.VideoClipRef`` over all frames, decoded at sample time by ``DecodeVideoTransform``
(torchcodec); skipped, with the reason printed, where that is unavailable.

Run: ``python benchmarks/bench_video_loading.py [--episodes 40] [--steps 50] [--size 64]``
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import statistics
import sys
import tempfile
import time
from operator import itemgetter
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_goalplan.data import (
    DEFAULT_KEY_MAP,
    LeRobotWriter,
    load_lerobot_dataset,
    make_replay_buffer,
)

VIDEO_FEATURE = "observation.image"


def make_episode(index: int, steps: int, size: int) -> TensorDict:
    """A deterministic episode: moving colour gradients plus a small state vector."""
    t = torch.arange(steps, dtype=torch.float32)[:, None]
    obs = index + t / steps + torch.arange(6) / 10
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    phase = 4 * t[:, :, None] + 25 * index
    red = ((xx * 4 + phase) % 256).float()
    green = ((yy * 4 + 2 * phase) % 256).float()
    blue = (128 + 100 * torch.sin((xx + yy) / 9 + phase / 20)).clamp(0, 255)
    pixels = torch.stack([red, green, blue], -1).to(torch.uint8)
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[-1] = True
    return TensorDict(
        {
            "observation": obs,
            "action": torch.sin(t + index).expand(steps, 2).clone(),
            "pixels": pixels,
            ("next", "observation"): obs + 1 / steps,
            ("next", "reward"): -t,
            ("next", "done"): done,
            ("next", "terminated"): torch.zeros(steps, 1, dtype=torch.bool),
            ("next", "truncated"): done.clone(),
        },
        [steps],
    )


def median_ms(fn, iters: int) -> float:
    fn()  # warm-up (opens decoders, builds slice-sampler caches)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def lazy_unavailable(root: Path) -> str | None:
    """Why the lazy path cannot run here (no VideoClipRef, torchcodec fails), else None."""
    try:
        from torchrl.data import VideoClipRef
        from torchrl.data.video import clear_video_decoder_cache
        from torchrl.envs.transforms import DecodeVideoTransform  # noqa: F401

        path = str(next((root / "videos").rglob("*.mp4")))
        VideoClipRef(sources=(path,), frame_index=torch.zeros(1, dtype=torch.long)).decode()
        clear_video_decoder_cache()
    except Exception as err:  # noqa: BLE001 - any failure only skips the lazy row
        return f"{type(err).__name__}: {err}"
    return None


def build_lazy(root: Path, batch: int):
    """Low-dim columns via our loader (video left out) plus one VideoClipRef over every frame,
    in a replay buffer that decodes on sample."""
    import pyarrow.parquet as pq
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, VideoClipRef
    from torchrl.envs.transforms import DecodeVideoTransform

    info = json.loads((root / "meta" / "info.json").read_text())
    feats, col = info["features"], f"videos/{VIDEO_FEATURE}"
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    eps = sorted(
        (r for f in files for r in pq.read_table(f).to_pylist()), key=itemgetter("episode_index")
    )
    sources: list[str] = []
    frame_index, file_id = [], []
    for row in eps:
        chunk, file = int(row[f"{col}/chunk_index"]), int(row[f"{col}/file_index"])
        path = str(
            root
            / info["video_path"].format(video_key=VIDEO_FEATURE, chunk_index=chunk, file_index=file)
        )
        sources += [path] if path not in sources else []
        first, n = round(float(row[f"{col}/from_timestamp"]) * info["fps"]), int(row["length"])
        frame_index.append(torch.arange(first, first + n))
        file_id.append(torch.full((n,), sources.index(path)))
    frame_index = torch.cat(frame_index)
    ref = VideoClipRef(
        sources=tuple(sources),
        frame_index=frame_index,
        file_id=torch.cat(file_id),
        batch_size=frame_index.shape,
    )
    low_dim = {f for f, ft in feats.items() if ft["dtype"] != "video"}
    key_map = {f: k for f, k in DEFAULT_KEY_MAP.items() if f in low_dim}
    data = load_lerobot_dataset(root, key_map=key_map)
    assert data.shape[0] == ref.shape[0], (data.shape, ref.shape)
    data.set("frames", ref)

    def buffer(sampler=None):
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(data.shape[0]),
            sampler=sampler,
            batch_size=batch,
            transform=DecodeVideoTransform(in_keys=["frames"], out_keys=["pixels"]),
        )
        rb.extend(data)
        return rb

    return ref, buffer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--steps", type=int, default=50, help="steps per episode")
    parser.add_argument("--size", type=int, default=64, help="frame height and width (>= 32)")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--slice-len", type=int, default=32)
    parser.add_argument("--iters", type=int, default=50, help="eager draws timed (median)")
    parser.add_argument("--lazy-iters", type=int, default=20, help="lazy draws timed (median)")
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="tiny: 2 episodes x 10 steps of 32x32, batch 8, 2 draws",
    )
    args = parser.parse_args(argv)
    if args.smoke:
        args.episodes, args.steps, args.size, args.batch = 2, 10, 32, 8
        args.slice_len, args.iters, args.lazy_iters = 4, 2, 2
    torch.manual_seed(0)
    cpu = next(
        (ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if "model name" in ln), "?"
    )
    versions = ", ".join(
        f"{p} {importlib.metadata.version(p)}" for p in ("torch", "torchrl", "lerobot")
    )
    print(f"CPU: {cpu} ({torch.get_num_threads()} torch threads); {versions}")
    print(
        f"dataset: {args.episodes} episodes x {args.steps} steps, {args.size}x{args.size} RGB "
        f"AV1 video; batch {args.batch}, slices of {args.slice_len}"
    )
    tmp = tempfile.TemporaryDirectory(prefix="bench_video_")
    root = Path(tmp.name) / "ds"
    episodes = [make_episode(i, args.steps, args.size) for i in range(args.episodes)]
    t0 = time.perf_counter()
    with LeRobotWriter(root, episodes[0][0], fps=10, task="bench", image_mode="video") as w:
        for ep in episodes:
            w.add_episode(ep)
    print(f"write: {time.perf_counter() - t0:.2f} s")

    # Eager. missing_next="skip" keeps every frame (no shifted ("next", "pixels") copy), so the
    # rows match the lazy reference one to one.
    loads = []
    for _ in range(3):
        t0 = time.perf_counter()
        data = load_lerobot_dataset(root, missing_next="skip")
        loads.append(time.perf_counter() - t0)
        if loads[-1] > 20:
            break
    pixels = data["pixels"]
    uni = make_replay_buffer(data, batch_size=args.batch)
    sl = make_replay_buffer(data, batch_size=args.batch, slice_len=args.slice_len)
    uniform, sliced = (median_ms(rb.sample, args.iters) for rb in (uni, sl))
    held = pixels.numel() * pixels.element_size()
    rows = [("eager (PyAV at load)", min(loads), held, uniform, sliced)]

    reason = lazy_unavailable(root)
    if reason is None:
        from torchrl.data import SliceSampler

        t0 = time.perf_counter()
        ref, buffer = build_lazy(root, args.batch)
        lazy_uni = buffer()
        build = time.perf_counter() - t0
        lazy_sl = buffer(SliceSampler(slice_len=args.slice_len, traj_key="episode"))
        # Correctness at sampled indices: decoded (C, H, W) frames vs the eager (H, W, C) ones
        # (a SliceSampler's "index" is [B, 1] for a 1-d storage).
        diffs = []
        for rb in (lazy_uni, lazy_sl):
            batch = rb.sample()
            idx = batch["index"].reshape(batch.shape[0], -1)[:, 0]
            got = batch["pixels"].permute(0, 2, 3, 1).float()
            diffs.append((got - pixels[idx].float()).abs().mean().item())
            assert diffs[-1] < 3, f"lazy frames differ from eager: mean abs diff {diffs[-1]:.2f}"
            assert torch.equal(batch["observation"], data["observation"][idx])
        print(f"lazy check: frames match eager ones (mean abs diff {max(diffs):.3f} on uint8)")
        held = sum(t.numel() * t.element_size() for t in (ref.frame_index, ref.file_id))
        uniform, sliced = (median_ms(rb.sample, args.lazy_iters) for rb in (lazy_uni, lazy_sl))
        rows.append(("lazy (VideoClipRef + torchcodec)", build, held, uniform, sliced))
    else:
        print(f"lazy path skipped: {reason}")

    print()
    print(
        "| path | load/build time (s) | memory held (pixels) | uniform sample (ms/batch of "
        f"{args.batch}) | slice sample (ms/batch of {args.batch}) |"
    )
    print("|---|---|---|---|---|")
    for name, load, held, uniform, sliced in rows:
        mem = f"{held / 2**20:.2f} MiB" if held >= 2**20 else f"{held / 2**10:.1f} KiB"
        print(f"| {name} | {load:.2f} | {mem} | {uniform:.2f} | {sliced:.2f} |")
    tmp.cleanup()

    return 0


if __name__ == "__main__":
    sys.exit(main())
