"""The threaded frame pipeline (dwg.runtime.pipeline, used by dwg.runtime.player.play): the same
frames in the same order as the sequential loop, errors from any stage abort the sinks and
propagate, and the queues bound how far a stage runs ahead (memory flat in motion length)."""
import threading
import time

import numpy as np
import pytest

from dwg.runtime.avatar import Avatar
from dwg.runtime.motion import load_motion, resample
from dwg.runtime.pipeline import SinkThread, prefetched
from dwg.runtime.play import sample_paths
from dwg.runtime.player import circling_cameras, play


class Collect:
    """A sink keeping its frames; ``fail_at`` makes write raise on that frame."""

    def __init__(self, fail_at=None):
        self.frames, self.closed, self.aborted, self.fail_at = [], False, False, fail_at

    def write(self, rgb):
        if len(self.frames) == self.fail_at:
            raise OSError("disk full")
        self.frames.append(np.array(rgb))

    def close(self):
        self.closed = True

    def abort(self):
        self.aborted = True


@pytest.fixture(scope="module")
def sample():
    avatar_path, motion_path = sample_paths()
    return Avatar.load(avatar_path), resample(load_motion(motion_path), 30.0)


def test_threaded_play_gives_the_sequential_frames_in_order(sample):
    avatar, motion = sample
    n = 7
    cams = circling_cameras(avatar, n, 32)  # every frame differs, so an order slip would show
    seq, par = Collect(), Collect()
    s0 = play(avatar, motion, cams, (1.0, 1.0, 1.0), [seq], chunk=3, max_frames=n, pose_ahead=0, encode_ahead=0)
    seen = []
    s1 = play(avatar, motion, cams, (1.0, 1.0, 1.0), [par], chunk=3, max_frames=n, pose_ahead=2, encode_ahead=2,
              on_frame=seen.append)
    assert s0["frames"] == s1["frames"] == n and seen == list(range(n))
    assert seq.closed and par.closed and not par.aborted
    assert len(par.frames) == n
    for k in range(n):
        assert np.array_equal(seq.frames[k], par.frames[k]), k
    assert not np.array_equal(par.frames[0], par.frames[3])


def test_a_sink_error_aborts_every_sink_and_propagates(sample):
    avatar, motion = sample
    bad, good = Collect(fail_at=2), Collect()
    with pytest.raises(OSError, match="disk full"):
        play(avatar, motion, circling_cameras(avatar, 40, 16), (1.0, 1.0, 1.0), [good, bad], chunk=2,
             max_frames=40)
    assert bad.aborted and good.aborted and not good.closed and not bad.closed
    assert len(bad.frames) == 2 and len(good.frames) == 3  # good wrote frame 2 before bad failed on it


def test_a_posing_error_reaches_the_caller_after_the_frames_before_it(sample):
    avatar, motion = sample

    class Breaks:
        num_frames = motion.num_frames

        def params(self, start, stop, *a, **kw):
            if start >= 4:
                raise RuntimeError("corrupt motion at frame 4")
            return motion.params(start, stop, *a, **kw)

        def __getattr__(self, name):
            return getattr(motion, name)

    sink = Collect()
    with pytest.raises(RuntimeError, match="corrupt motion at frame 4"):
        play(avatar, Breaks(), circling_cameras(avatar, 12, 16), (1.0, 1.0, 1.0), [sink], chunk=2, max_frames=12)
    assert sink.aborted and not sink.closed and len(sink.frames) == 4


def test_prefetch_runs_at_most_depth_ahead_and_stops_when_closed():
    made = []

    def producer():
        for i in range(10_000):
            made.append(i)
            yield i

    before = set(threading.enumerate())
    gen = prefetched(producer(), depth=2)
    lead = []
    for i, item in enumerate(gen):
        assert item == i
        time.sleep(0.002)  # a slow consumer: the producer would race ahead if nothing held it
        lead.append(len(made) - (i + 1))
        if i == 40:
            break
    gen.close()
    # queue (2) + the item the worker holds while the queue is full: never more made than that
    assert max(lead) <= 3 and len(made) <= 41 + 3
    time.sleep(0.2)
    assert not [t for t in set(threading.enumerate()) - before if t.name == "dwg-prefetch"]


def test_sink_thread_keeps_at_most_depth_frames_waiting():
    gate = threading.Event()
    written = []

    class Slow:
        def write(self, rgb):
            gate.wait()
            written.append(rgb)

        def close(self):
            pass

        def abort(self):
            pass

    w = SinkThread([Slow()], depth=2)
    frames = [np.full((2, 2, 3), k, np.uint8) for k in range(6)]
    putter = threading.Thread(target=lambda: [w.put(f) for f in frames])
    putter.start()
    deadline = time.monotonic() + 10
    while w._q.qsize() < 2 and time.monotonic() < deadline:  # a loaded machine may be slow to get there
        time.sleep(0.01)
    time.sleep(0.2)
    # one in write (blocked), two queued; the fourth put waits however long the sink takes
    assert putter.is_alive() and w._q.qsize() == 2 and not written
    gate.set()
    putter.join()
    w.finish()
    assert [int(f[0, 0, 0]) for f in written] == list(range(6)) and all(a is b for a, b in zip(written, frames))


def test_frame_groups_pose_the_frames_one_call_poses(sample):
    """Avatar.pose splits F frames into groups of two or more, one per worker, each on one-thread
    sessions, at once: the numbers of posing all F in one call, for an uneven split and with
    per-frame shape."""
    avatar, motion = sample
    avatar_path, _ = sample_paths()
    one = Avatar.load(avatar_path, threads=1)
    three = Avatar.load(avatar_path, threads=3)
    assert one.frame_workers == 1 and three.frame_workers == 3
    params = three.motion_params(motion, 0, 7)  # groups of 3, 2 and 2 frames
    betas = np.random.default_rng(0).normal(scale=0.5, size=(7, 4)).astype(np.float32)
    a, b = one.pose(params, betas), three.pose(params, betas)
    # only the second posed in groups
    # (the sample's NRDeform is the identity, which posing skips)
    assert not one._group_sessions and set(three._group_sessions) == {"skinning", "free_skinning", "bound_skinning"}
    for field in ("means", "quats", "scales", "joints", "body_vertices"):
        x, y = getattr(a, field), getattr(b, field)
        assert x.shape == y.shape and x.shape[0] == 7, field
        np.testing.assert_array_equal(x, y, err_msg=field)
    assert not np.array_equal(a.means[0], a.means[6])  # the frames differ, so a misplaced group would show
    assert three.timings["skinning"] > 0 and three.timings["deformation"] > 0


@pytest.mark.parametrize("threads", [1, 2])
def test_a_failed_load_is_one_asset_error_and_leaves_no_thread_behind(threads):
    """Avatar builds its static inputs on a worker while the sessions open: a singular bind matrix
    is still the one AssetError line, so is a graph that fails to open, and failed loads leave no
    worker threads running."""
    import dataclasses
    import gc

    from dwg.usd import AssetError, GraphRecord, read_avatar

    asset = read_avatar(sample_paths()[0])
    bind = asset.skeleton.bind_transforms.copy()
    bind[3, :3, :3] = 0.0
    singular = dataclasses.replace(asset, skeleton=dataclasses.replace(asset.skeleton, bind_transforms=bind))
    broken = dataclasses.replace(asset, graphs=dict(
        asset.graphs, skinning=GraphRecord(b"not onnx", asset.graphs["skinning"].interface_version)))
    before = threading.active_count()
    for _ in range(3):
        with pytest.raises(AssetError, match=r"^singular\.usdz: Skeleton\.bindTransforms: a bind matrix is singular"):
            Avatar(singular, "singular.usdz", threads=threads)
        with pytest.raises(AssetError, match=r"^broken\.usdz: Graphs/skinning\.dwg:onnx: onnxruntime cannot load"):
            Avatar(broken, "broken.usdz", threads=threads)
    gc.collect()
    deadline = time.monotonic() + 5.0
    while threading.active_count() > before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert threading.active_count() <= before
