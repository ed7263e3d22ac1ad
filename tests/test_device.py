"""The one device module: device names and the stage-1 frames per batch."""
import pytest

from animamimic_addon.device import (
    BATCH_BYTES_PER_PIXEL,
    BATCH_GPU_BUDGET,
    CPU_BATCH_FRAMES,
    frames_per_batch,
    frames_that_fit,
    resolve_device,
)
from animamimic_addon.errors import InputError


def test_unknown_device_names_are_refused():
    with pytest.raises(InputError):
        resolve_device("tpu")
    assert resolve_device("cpu") == "cpu"


def test_a_requested_batch_is_kept_and_clamped_to_the_clip():
    assert frames_per_batch(5, 49, "cpu", 256 * 256) == 5
    assert frames_per_batch(64, 49, "cpu", 256 * 256) == 49


def test_auto_on_the_cpu_keeps_batches_of_sixteen():
    assert frames_per_batch(0, 49, "cpu", 256 * 256) == CPU_BATCH_FRAMES
    assert frames_per_batch(0, 7, "cpu", 256 * 256) == 7


def test_auto_on_a_gpu_takes_every_frame_that_fits_the_memory_budget():
    big = 80 * 2 ** 30
    assert frames_that_fit(big, 256 * 256, 49) == 49  # a whole default clip in one batch
    per = BATCH_BYTES_PER_PIXEL * 2048 * 2048
    assert frames_that_fit(big, 2048 * 2048, 1000) == BATCH_GPU_BUDGET // per  # capped by 8 GiB
    small = 2 ** 30  # a 1 GiB card: 40 % of it
    assert frames_that_fit(small, 512 * 512, 1000) == int(0.4 * small // (BATCH_BYTES_PER_PIXEL * 512 * 512))
    assert frames_that_fit(0, 512 * 512, 49) == 1  # never zero
