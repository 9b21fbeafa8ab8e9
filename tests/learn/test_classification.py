"""Classification: splits, Acc@k, augmentations, torchvision-layout ResNets and short training runs."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from perfception.errors import InputError
from perfception.learn.augment import NO_AUGMENT, Augment2dConfig
from perfception.learn.classification import (
    ClassifierTrainer,
    ClassifyConfig,
    Sample,
    background_swap,
    classification_metrics,
    evaluate,
    load_or_make_splits,
    make_splits,
    topk_correct,
    voxel_batch,
)
from perfception.learn.classification.samples import ImageView
from perfception.learn.config import SgdConfig
from perfception.learn.loading import SceneCache
from perfception.learn.models.resnet2d import CONFIGS_2D, resnet2d
from perfception.learn.segmentation.data import VoxelScene
from perfception.run.job import run_steps


def test_splits_are_per_class_80_10_10_and_depend_only_on_the_seed():
    ids = [f"{c}{i}" for c in "ab" for i in range(10)] + [f"c{i}" for i in range(5)]
    labels = [i[0] for i in ids]
    s = make_splits(ids, labels, seed=3)
    assert make_splits(ids[::-1], labels[::-1], seed=3) == s  # not the listing order
    for c, (n_train, n_val, n_test) in {"a": (8, 1, 1), "b": (8, 1, 1), "c": (3, 1, 1)}.items():
        assert [sum(i.startswith(c) for i in s[k]) for k in ("train", "val", "test")] == [n_train, n_val, n_test]
    assert sorted(s["train"] + s["val"] + s["test"]) == sorted(ids)
    assert make_splits(ids, labels, seed=4) != s
    # adding a class leaves the others' splits alone
    more = make_splits(ids + ["d0", "d1", "d2"], labels + ["d"] * 3, seed=3)
    assert [i for i in more["test"] if not i.startswith("d")] == s["test"]


def test_a_class_with_too_few_scenes_or_a_scene_without_a_label_is_refused():
    with pytest.raises(InputError, match="class 'b' has 2 scene"):
        make_splits(["a1", "a2", "a3", "b1", "b2"], ["a", "a", "a", "b", "b"])
    with pytest.raises(InputError, match="have no label"):
        make_splits(["a1"], [None])


def test_the_manifests_splits_win_and_splits_json_is_reused(tmp_path):
    ids, labels = ["a1", "a2", "b1", "b2"], ["a", "a", "b", "b"]
    s = load_or_make_splits(tmp_path / "splits.json", ids, labels, given=["train", "test", "train", "test"])
    assert s == {"train": ["a1", "b1"], "val": [], "test": ["a2", "b2"]}
    assert load_or_make_splits(tmp_path / "splits.json", ids, labels) == s
    with pytest.raises(InputError, match="delete splits.json"):
        load_or_make_splits(tmp_path / "splits.json", ids + ["c1"], labels + ["c"])


def test_acc_at_k_against_a_hand_count():
    scores = np.array([[0.1, 0.5, 0.4], [0.7, 0.2, 0.1], [0.3, 0.3, 0.4], [0.2, 0.5, 0.3]])
    labels = np.array([2, 0, 1, 0])
    # top-1: [1, 0, 2, 1] -> only sample 1 right; top-2: {1,2} {0,1} {2,0}* {1,2} -> samples 0, 1 right
    assert topk_correct(scores, labels, 1).tolist() == [False, True, False, False]
    assert topk_correct(scores, labels, 2).tolist() == [True, True, False, False]
    m = classification_metrics(scores, labels, ["x", "y", "z"])
    assert m["acc1"] == 0.25 and m["acc5"] == 1.0  # k capped at the 3 classes
    assert m["confusion"] == [[1, 1, 0], [0, 0, 1], [0, 1, 0]]
    assert m["per_class"] == {"x": 0.5, "y": 0.0, "z": 0.0}


def test_background_augmentation_equals_a_hand_composite():
    h = w = 41
    fg = np.zeros((h, w, 3), np.float32)
    fg[...] = (1.0, 0.2, 0.0)
    alpha = np.full((h, w), 0.25, np.float32)
    bg_own = np.zeros((h, w, 3), np.float32)
    bg_other = np.zeros((h, w, 3), np.float32)
    bg_other[...] = (0.0, 0.4, 0.8)
    view, other = ImageView(fg, fg, alpha, bg_own), ImageView(bg_other, None, None, bg_other)
    s = np.random.default_rng(7).uniform(0.5, 1.5)  # the scale the augmentation draws first
    out = background_swap(view, other, np.random.default_rng(7))
    hand = 0.25 * fg[0, 0] + 0.75 * bg_other[0, 0]
    np.testing.assert_allclose(out[20, 20], hand, atol=1e-6)  # inside the (scaled) foreground
    if s < 0.9:  # the foreground shrank: its border shows the other background alone
        np.testing.assert_allclose(out[0, 0], bg_other[0, 0], atol=1e-6)


def test_the_trainer_pastes_over_another_scenes_background_only():
    a = ImageView(
        np.zeros((8, 8, 3), np.float32),
        np.ones((8, 8, 3), np.float32),
        np.zeros((8, 8), np.float32),
        np.full((8, 8, 3), 0.1, np.float32),
    )
    b = ImageView(
        np.zeros((8, 8, 3), np.float32),
        np.ones((8, 8, 3), np.float32),
        np.zeros((8, 8), np.float32),
        np.full((8, 8, 3), 0.9, np.float32),
    )
    cfg = ClassifyConfig(task="2d", bg_aug=1.0, class_names=("a", "b")).with_options(steps=2)
    t = ClassifierTrainer(cfg, [Sample("a", 0, views=[a]), Sample("b", 1, views=[b])])
    for _ in range(5):
        np.testing.assert_allclose(t.image(0, 0, t.rng), 0.9)  # alpha 0: all background, and b's
    t0 = ClassifierTrainer(replace(cfg, bg_aug=0.0), t.samples)
    np.testing.assert_allclose(t0.image(0, 0, t0.rng), 0.0)  # p = 0: the render itself


def test_the_schedule_warms_up_linearly_then_follows_a_cosine():
    sgd = SgdConfig(steps=100, warmup=0.1)
    assert [round(sgd.lr_factor(i), 3) for i in (0, 4, 9)] == [0.1, 0.5, 1.0]
    assert sgd.lr_factor(10) == pytest.approx(1.0) and sgd.lr_factor(55) == pytest.approx(0.5)
    assert SgdConfig(steps=100, warmup=0.0).lr_factor(0) == 1.0
    # without a warm-up, torch's cosine annealing to 0
    opt = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=1.0)
    cosine = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=100)
    for i in range(100):
        assert SgdConfig(steps=100).lr_factor(i) == pytest.approx(cosine.get_last_lr()[0], abs=1e-9)
        opt.step()
        cosine.step()


TORCHVISION_PARAMETERS = {  # torchvision.models.<name>(): sum(p.numel() for p in m.parameters())
    "resnet18": 11_689_512,
    "resnet34": 21_797_672,
    "resnet50": 25_557_032,
    "resnet101": 44_549_160,
    "resnet152": 60_192_808,
    "resnext50_32x4d": 25_028_904,
    "resnext101_32x8d": 88_791_336,
    "wide_resnet50_2": 68_883_240,
    "wide_resnet101_2": 126_886_696,
}


@pytest.mark.parametrize("name", list(CONFIGS_2D))
def test_2d_resnets_have_torchvisions_parameter_counts(name):
    assert sum(p.numel() for p in resnet2d(name).parameters()) == TORCHVISION_PARAMETERS[name]


def torchvision_resnet_keys(blocks, bottleneck, width=64, groups=1, num_classes=1000):
    """torchvision's state-dict keys and shapes, written from its architecture description."""
    keys = {
        "conv1.weight": (64, 3, 7, 7),
        "fc.weight": (num_classes, 512 * (4 if bottleneck else 1)),
        "fc.bias": (num_classes,),
    }

    def bn(prefix, c):
        for k in ("weight", "bias", "running_mean", "running_var"):
            keys[f"{prefix}.{k}"] = (c,)
        keys[f"{prefix}.num_batches_tracked"] = ()

    bn("bn1", 64)
    inplanes = 64
    for stage, (planes, n) in enumerate(zip((64, 128, 256, 512), blocks), start=1):
        out = planes * (4 if bottleneck else 1)
        for b in range(n):
            p = f"layer{stage}.{b}"
            if bottleneck:
                wd = int(planes * width / 64) * groups
                keys[f"{p}.conv1.weight"] = (wd, inplanes, 1, 1)
                keys[f"{p}.conv2.weight"] = (wd, wd // groups, 3, 3)
                keys[f"{p}.conv3.weight"] = (out, wd, 1, 1)
                bn(f"{p}.bn1", wd), bn(f"{p}.bn2", wd), bn(f"{p}.bn3", out)
            else:
                keys[f"{p}.conv1.weight"] = (planes, inplanes, 3, 3)
                keys[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
                bn(f"{p}.bn1", planes), bn(f"{p}.bn2", planes)
            if b == 0 and (stage > 1 or inplanes != out):
                keys[f"{p}.downsample.0.weight"] = (out, inplanes, 1, 1)
                bn(f"{p}.downsample.1", out)
            inplanes = out
    return keys


@pytest.mark.parametrize(
    "name, blocks, bottleneck, width, groups",
    [
        ("resnet18", (2, 2, 2, 2), False, 64, 1),
        ("resnet50", (3, 4, 6, 3), True, 64, 1),
        ("resnext50_32x4d", (3, 4, 6, 3), True, 4, 32),
        ("wide_resnet50_2", (3, 4, 6, 3), True, 128, 1),
    ],
)
def test_a_state_dict_in_torchvisions_layout_loads_strictly(name, blocks, bottleneck, width, groups):
    keys = torchvision_resnet_keys(blocks, bottleneck, width, groups, num_classes=7)
    g = torch.Generator().manual_seed(0)
    # small values (and unit variances) keep 50 layers of activations finite
    state = {k: (torch.tensor(3) if s == () else torch.rand(s, generator=g) * 0.05) for k, s in keys.items()}
    for k in state:
        if k.endswith("running_var"):
            state[k] = 1 + state[k]
    state["fc.weight"].zero_()
    model = resnet2d(name, 7)
    model.load_state_dict(state, strict=True)
    model.eval()
    out = model(torch.rand(1, 3, 64, 64))
    torch.testing.assert_close(out[0], state["fc.bias"])  # the loaded head: zero weights, our bias
    assert torch.equal(model.layer1[0].conv1.weight, state["layer1.0.conv1.weight"])


def test_zero_init_residual_makes_every_block_start_as_the_identity_branch():
    m = resnet2d("resnet50", 3, zero_init_residual=True)
    assert all(not b.bn3.weight.detach().any() for layer in (m.layer1, m.layer2, m.layer3, m.layer4) for b in layer)


def _shape_scene(kind: int, rng) -> VoxelScene:
    g = np.stack(np.meshgrid(*[np.arange(12)] * 3, indexing="ij"), -1).reshape(-1, 3).astype(np.float64)
    c = g - 5.5 + rng.normal(0, 0.3, 3)
    r = np.linalg.norm(c, axis=1)
    keep = {0: r < 5, 1: np.abs(c[:, :2]).max(1) < 1.6, 2: np.abs(c[:, 2]) < 1.2}[kind]  # ball, pole, plate
    p = g[keep]
    n = len(p)
    return VoxelScene(
        f"s{kind}", p, 1.0, None, np.full(n, 5.0, np.float32), rng.normal(0, 0.1, (n, 27)).astype(np.float32)
    )


@pytest.mark.slow
def test_a_short_3d_run_learns_an_easy_set_well_above_chance():
    rng = np.random.default_rng(0)
    train = [Sample(f"t{i}", i % 3, voxels=_shape_scene(i % 3, rng)) for i in range(12)]
    test = [Sample(f"v{i}", i % 3, voxels=_shape_scene(i % 3, rng)) for i in range(9)]
    cfg = ClassifyConfig(task="3d", features="none", class_names=("ball", "pole", "plate"))
    cfg = cfg.with_options(steps=80, batch_size=12, lr=0.1)
    t = ClassifierTrainer(cfg, train)
    run_steps(t, cfg.optim.steps, cfg.optim.steps, show_progress=False)
    m = evaluate(t.model, cfg, test)
    assert m["acc1"] >= 0.75, m  # chance is 1/3


def _shape_image(kind: int, rng, size=32) -> np.ndarray:
    img = rng.uniform(0, 1, (size, size, 3)).astype(np.float32) * 0.5
    yy, xx = np.mgrid[:size, :size]
    cy, cx = rng.uniform(10, 22, 2)
    mask = {
        0: (yy - cy) ** 2 + (xx - cx) ** 2 < 36,
        1: np.abs(xx - cx) < 2,
        2: np.abs(yy - cy) < 2,
    }[kind]
    # the colour is drawn apart from the class: only the shape tells it (a network that keyed on
    # colour alone would stay near chance)
    img[mask] = [(0.9, 0.1, 0.1), (0.1, 0.9, 0.1), (0.1, 0.1, 0.9)][int(rng.integers(3))]
    return img


@pytest.mark.slow
def test_a_short_2d_run_learns_an_easy_set_well_above_chance():
    rng = np.random.default_rng(1)
    train = [Sample(f"t{c}", c, views=[ImageView(_shape_image(c, rng)) for _ in range(20)]) for c in range(3)]
    test = [Sample(f"v{c}", c, views=[ImageView(_shape_image(c, rng)) for _ in range(10)]) for c in range(3)]
    cfg = ClassifyConfig(
        task="2d",
        image_size=32,
        bg_aug=0.0,
        augment2d=Augment2dConfig(crop_scale=(0.8, 1.0), color_jitter=0.1),
        class_names=("disk", "upright bar", "flat bar"),
    ).with_options(steps=40, batch_size=12, lr=0.05)
    t = ClassifierTrainer(cfg, train)
    run_steps(t, cfg.optim.steps, cfg.optim.steps, show_progress=False)
    m = evaluate(t.model, cfg, test)
    assert m["acc1"] >= 0.7, m  # chance is 1/3


@pytest.mark.parametrize("task", ["3d", "2d"])
def test_training_from_a_tiny_cache_in_worker_processes_takes_the_steps_of_training_from_a_list(task):
    rng = np.random.default_rng(2)
    if task == "3d":
        samples = [Sample(f"t{i}", i % 3, voxels=_shape_scene(i % 3, rng)) for i in range(6)]
    else:
        samples = [
            Sample(f"t{i}", i % 3, views=[ImageView(_shape_image(i % 3, rng)) for _ in range(3)]) for i in range(6)
        ]
    cfg = ClassifyConfig(task=task, features="none", image_size=32, class_names=("a", "b", "c"))
    cfg = cfg.with_options(steps=3, batch_size=3, lr=0.05)
    plain = ClassifierTrainer(cfg, samples)
    reads: list = []

    def read(i):
        reads.append(i)
        return samples[i]

    cache = SceneCache(list(range(6)), read, budget_bytes=1)  # under one sample: each drawn one is read again
    lazy = ClassifierTrainer(cfg, cache, workers=2)
    run_steps(plain, 3, 3, show_progress=False)
    run_steps(lazy, 3, 3, show_progress=False)
    assert reads == []  # the workers read, each with its own cache; this process read nothing
    a, b = plain.model.state_dict(), lazy.model.state_dict()
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=1e-6, msg=k)
    assert any(not torch.equal(v, ClassifierTrainer(cfg, samples).model.state_dict()[k]) for k, v in a.items())


def test_a_voxel_batch_is_one_sparse_tensor_with_a_batch_index_per_scene():
    rng = np.random.default_rng(0)
    scenes = [_shape_scene(k, rng) for k in range(3)]
    x = voxel_batch(scenes, "SH+D", NO_AUGMENT, rng)
    counts = torch.bincount(x.coords.coords[:, 0].long()).tolist()
    assert counts == [len(s) for s in scenes] and x.feats.shape[1] == 28
    assert json.dumps(ClassifyConfig().to_json())  # the config is plain JSON
