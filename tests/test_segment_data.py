"""The segmentation input pipeline: YCbCr + local contrast normalisation, resizing, the dataset
reader and the deterministic, prefetched, augmented batches."""

from __future__ import annotations

import json
import threading

import cv2
import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.config import TrainConfig
from sewer_jax.errors import InputError
from sewer_jax.segment import data
from sewer_jax.segment.train import sampling_weights
from sewer_jax.synth.wall.spec import CLASS_NAMES


def brute_force_normalisation(ycbcr: np.ndarray, half: int, min_std: float) -> np.ndarray:
    """Per pixel: the box's rows clipped to the image, its columns wrapped round the pipe."""
    rows, cols = ycbcr.shape[:2]
    out = np.zeros_like(ycbcr)
    for i in range(rows):
        for j in range(cols):
            box = ycbcr[max(0, i - half):i + half + 1][:, [(j + d) % cols
                                                          for d in range(-half, half + 1)]]
            box = box.reshape(-1, 3)
            out[i, j] = (ycbcr[i, j] - box.mean(0)) / np.maximum(box.std(0), min_std)
    return out


@pytest.fixture(scope="module")
def textured():
    rng = np.random.default_rng(0)
    return rng.integers(20, 236, (2, 12, 20, 3)).astype(np.uint8)


def test_ycbcr_matches_opencv(textured):
    ours = np.asarray(data.rgb_to_ycbcr(textured[0]))
    reference = cv2.cvtColor(textured[0].astype(np.float32) / 255, cv2.COLOR_RGB2YCrCb)
    np.testing.assert_allclose(ours, reference[..., [0, 2, 1]], atol=1e-3)


def test_preprocess_is_the_windowed_normalisation(textured):
    out = np.asarray(data.preprocess(textured, window=5, min_std=0.01))
    assert out.shape == textured.shape and out.dtype == np.float32
    for image, result in zip(textured, out):
        ycbcr = np.asarray(data.rgb_to_ycbcr(image))
        np.testing.assert_allclose(result, brute_force_normalisation(ycbcr, 2, 0.01), atol=1e-4)


def test_preprocess_wraps_round_the_pipe(textured):
    out = np.asarray(data.preprocess(textured, window=7))
    rolled = np.asarray(data.preprocess(np.roll(textured, 5, axis=2), window=7))
    np.testing.assert_allclose(rolled, np.roll(out, 5, axis=2), atol=1e-4)


def test_preprocess_ignores_brightness_and_contrast_of_the_wall(textured):
    # A darker, lower-contrast wall (another material, the flash further away) looks the same
    # to the network wherever its texture stands above the deviation floor.
    image = textured[0].astype(np.float32)
    dimmer = 0.6 * image + 12.0                      # gain on RGB, offset on every channel
    base = np.asarray(data.preprocess(image, window=5, min_std=1e-4))
    other = np.asarray(data.preprocess(dimmer, window=5, min_std=1e-4))
    np.testing.assert_allclose(other[..., 0], base[..., 0], atol=1e-3)  # luma
    np.testing.assert_allclose(other[..., 1:], base[..., 1:], atol=1e-3)  # chroma scales too


def test_preprocess_floors_the_deviation_of_flat_regions():
    flat = np.full((8, 16, 3), 120, np.uint8)
    flat[4, 3] = 121  # one grey level: noise, not a feature
    out = np.asarray(data.preprocess(flat, window=5, min_std=0.04))
    assert np.abs(out).max() < (1 / 255) / 0.04 + 1e-6
    for window in (0, 4):  # a 4-px window would have been a 5-px box
        with pytest.raises(ValueError, match="odd"):
            data.preprocess(flat, window=window)


def test_labels_resize_to_the_class_under_each_network_pixel_centre():
    labels = np.random.default_rng(1).integers(0, 9, (600, 1200)).astype(np.uint8)
    small = data.resize_labels(labels, (256, 512))
    rows = ((np.arange(256) + 0.5) * 600 / 256).astype(int)
    cols = ((np.arange(512) + 0.5) * 1200 / 512).astype(int)
    np.testing.assert_array_equal(small, labels[np.ix_(rows, cols)])


def test_images_resize_by_area_averaging():
    image = np.random.default_rng(2).integers(0, 256, (600, 1200, 3)).astype(np.uint8)
    half = data.resize_image(image, (300, 600))
    means = image.reshape(300, 2, 600, 2, 3).astype(np.float64).mean(axis=(1, 3))
    assert np.abs(half.astype(np.float64) - means).max() <= 0.5 + 1e-9


# ---------------------------------------------------------------------- the dataset folder
def write_dataset(root, counts={"train": 5, "val": 1, "test": 2}, shape=(12, 24), seed=0):
    """A SPEC §7 folder of random chunks; labels encode the chunk index in their first pixel."""
    rng = np.random.default_rng(seed)
    index = 0
    for split, count in counts.items():
        for k in range(count):
            image = rng.integers(0, 256, (*shape, 3)).astype(np.uint8)
            label = rng.integers(0, 9, shape).astype(np.uint8)
            label[0, 0] = index % 9
            io.write_image(root / split / "images" / f"{k:06d}.png", image)
            io.write_image(root / split / "labels" / f"{k:06d}.png", label)
            index += 1
    io.atomic_write_json(root / "dataset.json", {
        "format": data.FORMAT, "classes": list(CLASS_NAMES), "chunk": list(shape),
        "mm_per_px": 0.785, "walls": {}})
    return root


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("dataset"))


def test_dataset_reads_chunks_of_a_split(dataset_root):
    train = data.SegmentationDataset(dataset_root, "train")
    assert len(train) == 5
    image, label = train[3]
    assert image.shape == (12, 24, 3) and image.dtype == np.uint8
    assert label.shape == (12, 24) and label.dtype == np.uint8
    np.testing.assert_array_equal(image, io.read_image(dataset_root / "train/images/000003.png"))
    assert len(data.SegmentationDataset(dataset_root, "all")) == 8
    assert data.SegmentationDataset(dataset_root, "test")[1][1][0, 0] == 7


def test_several_folders_read_as_one_split_in_order(tmp_path, dataset_root):
    other = write_dataset(tmp_path / "other", counts={"train": 3, "val": 2}, seed=1)
    meta = json.loads((other / "dataset.json").read_text())
    io.atomic_write_json(other / "dataset.json", {**meta, "mm_per_px": 0.5})
    union = data.open_split([dataset_root, other], "train")
    first, second = (data.SegmentationDataset(root, "train") for root in (dataset_root, other))
    assert isinstance(union, data.DatasetUnion) and len(union) == 8
    for index, (part, local) in enumerate([(first, k) for k in range(5)]
                                          + [(second, k) for k in range(3)]):
        np.testing.assert_array_equal(union[index][0], part[local][0])
        np.testing.assert_array_equal(union.label(index), part.label(local))
        assert union.mm_per_px(index) == (0.785 if part is first else 0.5)
    with pytest.raises(IndexError):
        union[8]
    assert len(data.open_split([other, dataset_root], "val")) == 3
    assert isinstance(data.open_split([other], "val"), data.SegmentationDataset)
    with pytest.raises(InputError) as err:  # each folder is checked like a single one
        data.open_split([dataset_root, tmp_path / "missing"], "train")
    assert "missing" in err.value.file
    with pytest.raises(InputError, match="listed twice") as err:
        data.open_split([dataset_root, other, dataset_root / "." ], "train")
    assert err.value.file == str(dataset_root / ".")


@pytest.mark.parametrize("damage, file_part, key", [
    (lambda root: (root / "dataset.json").unlink(), "dataset.json", None),
    (lambda root: (root / "dataset.json").write_text(json.dumps({"format": "other"})),
     "dataset.json", "format"),
    (lambda root: (root / "dataset.json").write_text(json.dumps(
        {"format": data.FORMAT, "classes": ["background", "defect"]})), "dataset.json", "classes"),
    (lambda root: (root / "train/labels/000002.png").unlink(), "000002.png", None),
])
def test_bad_dataset_folders_are_named(tmp_path, damage, file_part, key):
    root = write_dataset(tmp_path / "ds")
    damage(root)
    with pytest.raises(InputError) as err:
        data.SegmentationDataset(root, "train")
    assert file_part in str(err.value.file) and err.value.key == key


def test_bad_split_and_bad_label_maps_are_named(tmp_path):
    root = write_dataset(tmp_path / "ds")
    with pytest.raises(InputError, match="unknown split 'training'"):
        data.SegmentationDataset(root, "training")
    io.write_image(root / "train/labels/000001.png", np.zeros((12, 20), np.uint8))
    io.write_image(root / "train/labels/000004.png", np.zeros((12, 24, 3), np.uint8))
    train = data.SegmentationDataset(root, "train")
    with pytest.raises(InputError, match="label map is 12x20 but its image is 12x24") as err:
        train[1]
    assert err.value.file.endswith("000001.png")
    with pytest.raises(InputError, match="single-channel"):
        train[4]
    io.write_image(root / "train/labels/000000.png", np.full((12, 24), 12, np.uint8))
    with pytest.raises(InputError, match=r"0..8 or 255 \(not annotated\), found \[12\]"):
        train[0]


# ---------------------------------------------------------------------- batches
def test_epoch_plans_depend_only_on_seed_and_epoch():
    plan = data.epoch_plan(3000, 7, augment=True, seed=3, epoch=2, shuffle=True, drop_last=True)
    again = data.epoch_plan(3000, 7, augment=True, seed=3, epoch=2, shuffle=True, drop_last=True)
    other = data.epoch_plan(3000, 7, augment=True, seed=3, epoch=3, shuffle=True, drop_last=True)
    indices = np.concatenate([i for i, _ in plan])
    flips = np.concatenate([f for _, f in plan])
    assert len(plan) == 3000 // 7 and all(len(i) == 7 for i, _ in plan)
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
               for a, b in zip(plan, again))
    assert not np.array_equal(indices, np.concatenate([i for i, _ in other]))
    assert len(set(indices.tolist())) == len(indices)
    shares = np.bincount(flips, minlength=3) / len(flips)  # none, along, around: 1/3 each
    np.testing.assert_allclose(shares, 1 / 3, atol=0.03)
    plain = data.epoch_plan(10, 4, augment=False, seed=3, epoch=2, shuffle=False,
                            drop_last=False)
    assert [i.tolist() for i, _ in plain] == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    assert all((f == data.NO_FLIP).all() for _, f in plain)


def test_weighted_epoch_plans_draw_chunks_in_proportion():
    weights = np.array([1.0, 1.0, 1.0, 3.0])
    plans = [data.epoch_plan(4, 2, augment=True, seed=1, epoch=e, shuffle=True, drop_last=True,
                             weights=weights) for e in range(600)]
    indices = np.concatenate([i for plan in plans for i, _ in plan])
    flips = np.concatenate([f for plan in plans for _, f in plan])
    assert all(len(plan) == 2 for plan in plans)
    np.testing.assert_allclose(np.bincount(indices, minlength=4) / len(indices),
                               weights / weights.sum(), atol=0.03)
    # Each draw has its own flip, so a chunk drawn twice in an epoch is seen two ways too.
    np.testing.assert_allclose(np.bincount(flips[indices == 3], minlength=3)
                               / (indices == 3).sum(), 1 / 3, atol=0.04)
    again = data.epoch_plan(4, 2, augment=True, seed=1, epoch=7, shuffle=True, drop_last=True,
                            weights=weights)
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
               for a, b in zip(plans[7], again))
    with pytest.raises(ValueError, match="4 positive numbers"):
        data.epoch_plan(4, 2, augment=True, seed=1, epoch=0, shuffle=True, drop_last=True,
                        weights=np.array([1.0, 0.0, 1.0, 1.0]))


def test_repeat_factors_favour_chunks_of_rare_classes():
    presence = np.zeros((10, 9), bool)
    presence[:, 0] = True   # background everywhere: factor 1
    presence[:5, 1] = True  # joint in half the chunks: sqrt(0.4 / 0.5) < 1, so 1
    presence[9, 5] = True   # root in one chunk in ten: sqrt(0.4 / 0.1) = 2
    per_chunk, per_class = data.repeat_factors(presence, 0.4)
    np.testing.assert_allclose(per_class, [1, 1, 1, 1, 1, 2, 1, 1, 1])
    np.testing.assert_allclose(per_chunk, [1] * 9 + [2])
    presence[9, 8] = True   # a second rare class in the same chunk: the larger factor wins
    presence[:2, 8] = True
    per_chunk, per_class = data.repeat_factors(presence, 0.4)
    assert per_class[8] == pytest.approx(np.sqrt(0.4 / 0.3))
    np.testing.assert_allclose(per_chunk, [per_class[8]] * 2 + [1] * 7 + [2])
    np.testing.assert_allclose(data.repeat_factors(presence, 0.0)[0], 1.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        data.repeat_factors(presence, 1.5)


def test_class_presence_and_sampling_weights_read_the_label_maps(tmp_path):
    root = write_dataset(tmp_path / "ds", counts={"train": 3, "val": 1})
    for k, classes in enumerate(([0], [0, 1], [0, 1, 6])):
        label = np.zeros((12, 24), np.uint8)
        label[0, :len(classes)] = classes
        label[5, 5] = data.IGNORE_INDEX  # not annotated: no class
        io.write_image(root / "train" / "labels" / f"{k:06d}.png", label)
    train = data.SegmentationDataset(root, "train")
    expected = np.zeros((3, 9), bool)
    expected[:, 0] = True
    expected[1:, 1] = True
    expected[2, 6] = True
    np.testing.assert_array_equal(data.class_presence(train), expected)
    weights, factors = sampling_weights(train, TrainConfig(repeat_threshold=0.5))
    np.testing.assert_allclose(weights, [1, 1, np.sqrt(1.5)])  # obstacle: 1 of 3 chunks
    assert factors["obstacle"] == 1.225 and factors["joint"] == 1.0 and len(factors) == 9
    assert sampling_weights(train, TrainConfig()) == (None, None)


def test_batches_are_resized_flipped_and_preprocessed_chunks(dataset_root):
    train = data.SegmentationDataset(dataset_root, "train")
    size = (6, 12)
    out = list(data.batches(train, 2, size=size, augment=True, seed=5, epoch=0, window=3))
    plan = data.epoch_plan(len(train), 2, augment=True, seed=5, epoch=0, shuffle=True,
                           drop_last=True)
    assert len(out) == 2  # 5 chunks, static batches of 2: the odd one waits for another epoch
    by_hand = {data.NO_FLIP: lambda a: a, data.FLIP_ALONG: lambda a: a[::-1],  # rows: the axis
               data.FLIP_AROUND: lambda a: a[:, ::-1]}                          # columns
    drawn = {int(flip) for _, flips in plan for flip in flips}
    assert drawn - {data.NO_FLIP}, "seed 5 draws no flip: the check below would see none"
    for (images, labels), (indices, flips) in zip(out, plan):
        assert images.shape == (2, 6, 12, 3) and images.dtype == np.float32
        assert labels.shape == (2, 6, 12) and labels.dtype == np.uint8
        for k, (index, flip) in enumerate(zip(indices, flips)):
            image, label = train[int(index)]
            expected = by_hand[int(flip)](data.resize_image(image, size))
            np.testing.assert_allclose(images[k], data.preprocess(expected, window=3),
                                       atol=1e-5)
            np.testing.assert_array_equal(
                labels[k], by_hand[int(flip)](data.resize_labels(label, size)))
    again = list(data.batches(train, 2, size=size, augment=True, seed=5, epoch=0, window=3))
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(out, again))
    evaluation = list(data.batches(train, 2, size=size, augment=False, seed=0, epoch=0))
    assert [len(labels) for _, labels in evaluation] == [2, 2, 1]


def test_prefetch_hands_errors_to_the_caller_and_stops_when_closed():
    class Broken:
        def __len__(self):
            return 4

        def __getitem__(self, index):
            if index == 2:
                raise InputError("cannot decode image", file="x.png")
            return np.zeros((4, 8, 3), np.uint8), np.zeros((4, 8), np.uint8)

    stream = data.batches(Broken(), 1, size=(4, 8), augment=False, seed=0, epoch=0)
    assert next(stream)[0].shape == (1, 4, 8, 3)
    next(stream)
    with pytest.raises(InputError, match="cannot decode"):
        next(stream)

    before = threading.active_count()
    stream = data.prefetched(lambda: iter(range(10 ** 9)), depth=2)
    assert next(stream) == 0
    stream.close()
    assert threading.active_count() == before
