"""prefekf annotate on image data: each segment's own frames as a (looping) WebM clip, and
the session's config (image defaults, the pretrained backbone frozen)."""

from __future__ import annotations

import pytest
from pixel_kit import image_dataset

from prefekf.app.media import Media
from prefekf.app.records import Segment, image_annotation_config
from prefekf.common.fields import ConfigError
from prefekf.learning.config import RunConfig


def test_image_data_segments_are_videos_of_their_frames(tmp_path):
    pytest.importorskip("av")
    ds = image_dataset(n_traj=2, length=12, size=32)
    media = Media(ds, "f" * 64, cache_dir=tmp_path, size=96)
    try:
        assert media.kind == "video" and media.ext == "webm"
        path = media.video(Segment(0, 2, 6))
        assert path.is_file() and path.stat().st_size > 0
    finally:
        media.close()


def test_annotation_config_on_image_data_freezes_the_pretrained_backbone():
    ds = image_dataset(n_traj=2, length=12, size=32)
    cfg = image_annotation_config(RunConfig(dataset="x"), ds)
    assert cfg.image.finetune_steps == 0 and cfg.task.warmup == 150 and cfg.model.hidden == (256, 256)
    with pytest.raises(ConfigError, match="--finetune-steps"):
        image_annotation_config(RunConfig(dataset="x", finetune_steps=5), ds, finetune_given=True)
    from prefekf.data.datasets import make_synthetic

    assert image_annotation_config(RunConfig(dataset="x"), make_synthetic()) == RunConfig(dataset="x")
