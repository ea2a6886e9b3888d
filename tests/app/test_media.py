"""Segment media: MuJoCo videos from the file's simulator states, plots otherwise."""

from __future__ import annotations

import numpy as np
import pytest

from prefekf.app import Media
from prefekf.app.records import Segment, dataset_fingerprint
from prefekf.data.datasets import load_dataset, make_synthetic


@pytest.fixture(scope="module")
def cheetah_media(cheetah_file, tmp_path_factory):
    pytest.importorskip("av")
    ds = load_dataset(cheetah_file)
    m = Media(ds, dataset_fingerprint(ds), cache_dir=tmp_path_factory.mktemp("media"), size=96)
    if m.kind != "video":
        pytest.skip(f"no offscreen rendering here: {m.reason}")
    yield ds, m
    m.close()


def test_video_is_a_webm_of_the_segment_rendered_once(cheetah_media):
    import av

    ds, m = cheetah_media
    seg = Segment(1, 65, 30)  # trajectory 1 starts at 60
    path = m.video(seg)
    data = path.read_bytes()
    assert data[:4] == b"\x1a\x45\xdf\xa3"  # EBML: a Matroska/WebM file
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        assert stream.codec_context.name in ("vp8", "libvpx")
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(stream)]
        rate = float(stream.average_rate)
    assert len(frames) == 30 and frames[0].shape == (96, 96, 3)
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 1.0  # the cheetah moved
    assert rate == pytest.approx(20.0)  # HalfCheetah's control rate, real time at 1×
    mtime = path.stat().st_mtime_ns
    assert m.video(seg) == path and path.stat().st_mtime_ns == mtime  # cached, not rendered again
    m.prerender([Segment(2, 130, 10)])
    assert m.video(Segment(2, 130, 10)).is_file()


def test_media_names(cheetah_media):
    ds, m = cheetah_media
    assert m.kind == "video" and m.name(Segment(0, 5, 10)) == "5-10.webm"
    assert m.parse("5-10.webm") == Segment(0, 5, 10)
    assert m.parse("55-10.webm") is None       # crosses into the next trajectory
    assert m.parse("5-10.json") is None        # a video dataset serves videos


def test_datasets_without_simulator_state_get_plots():
    ds = make_synthetic(seed=0)
    m = Media(ds, dataset_fingerprint(ds))
    assert m.kind == "plot" and "qpos" in m.reason
    p = m.plot(Segment(0, 10, 20))
    assert p["features"] == ["s0", "s1", "s2", "s3"] and len(p["values"][0]) == 20 and p["task"] == "synthetic"
    lo, hi = np.percentile(ds.observations, [1, 99], axis=0)
    expected = np.clip((ds.observations[10:30, 2] - lo[2]) / (hi[2] - lo[2]), -0.25, 1.25)
    np.testing.assert_allclose(p["values"][2], expected, atol=1e-4)
