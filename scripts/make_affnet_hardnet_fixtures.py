#!/usr/bin/env python3
"""Golden fixtures for the `dog-affnet-hardnet` flavour (tests/features_affnet_hardnet.rs).

What is reproduced: OpenGlue's models/features/opencv/dog_affnet_harnet.py `DoGOpenCVAffNetHardNet`
(config/features/dog_opencv_affnet_hardnet.yaml: max_keypoints 2048, nms_diameter 9) on kornia 0.9.2
and cv2 5.1, imported from an extracted OpenGlue checkout (--openglue-src or $OPENGLUE_SRC):

    kpts, scores = detect_kpts_opencv(cv2.SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000),
                                      uint8 image, nms_radius 4.5, max_keypoints 2048)
    lafs = laf_from_opencv_SIFT_kpts(kpts)                       # kornia_moons, mr_size 6
    lafs = LAFOrienter(32, angle_detector=OriNet(True))(LAFAffNetShapeEstimator(True)(lafs, img), img)
    desc = HardNet(True)(extract_patches_from_pyramid(img, lafs, PS=32))

with the image fed as OpenGlue's extract_features.py feeds it (torch.FloatTensor(grey uint8) / 255.).

Ties: OpenCV gives a keypoint with several orientation peaks one copy per peak (same position and
response), and OpenGlue's nms_keypoints keeps whichever copy np.argsort(-responses) (unstable
quicksort) visits first, an order numpy does not specify. The fixtures are made with base.py's
`np.argsort` made stable, so that the first copy in OpenCV's order (the smallest angle) is kept, as
the Rust detector (and the sift-opencv fixtures) do; the script checks that OpenGlue's own order
gives the same keypoint centres and responses and prints for how many keypoints it picks another
copy (168 of 2048 on coffee, 43 of 509 on camera_256).

Weights: random, seeded, written first to fixtures/affnet_hardnet/weights/ under the names kornia's
`load_state_dict_from_url` caches the published files as (AffNet.pth, OriNet.pth,
checkpoint_liberty_with_aug.pth), in the published structure ({'epoch', 'state_dict'} with the
`features.<i>.*` keys of the published files and no `num_batches_tracked`) and in the legacy
(torch < 1.6, non-zip) format the published files use (torch.save with
_use_new_zipfile_serialization=False, the storage keys renumbered so that reruns are
byte-identical). OpenGlue's module then loads them through kornia's own loader: the directory is
installed as the torch hub cache (torch.hub.set_dir) so `pretrained=True` finds them. Convolutions are He-normal; every BatchNorm's running statistics are
set from the statistics its input actually has on the first photo's patches, then perturbed
(mean + 0.5 sigma N(0,1), var * exp(N(0, 0.3^2))), so that ignoring or misapplying them changes
the output; AffNet's last layer is scaled so that its outputs have a standard deviation of 0.3
(noticeable shape changes), OriNet's so that its two outputs are centred with pre-tanh standard
deviation 1 (angles spread over the circle). HardNet's 8x8 convolution weight (128x128x8x8, 4 MB in
float32) is saved as an overlapping strided view of a 74k-value pool (every output channel a window
of the pool shifted by 521 values), which torch.save stores once; the loaded tensor has the
published shape and dtype.

Photos: fixtures/sift/coffee.png (600x400, 2074 keypoints after NMS, so the top-k cuts) and
fixtures/sift/camera.png downscaled to 256x256 with cv2.INTER_AREA, written here as
fixtures/affnet_hardnet/camera_256.png (both 8-bit grey PNGs, decoded exactly on the Rust side).

Per photo, fixtures/affnet_hardnet/<name>.safetensors holds (CPU, float32, 1 thread), N keypoints in
OpenGlue's (argpartition) order:
- `det_lafs` (N, 2, 3): laf_from_opencv_SIFT_kpts of the keypoints after NMS and top-k;
  `responses` (N,): their SIFT responses (OpenGlue's scores);
- `affnet_out` (N, 3): AffNet's raw output (after tanh and the average pool);
  `aff_lafs` (N, 2, 3): LAFAffNetShapeEstimator's output;
- `orinet_angle` (N,): OriNet's angle in radians; `lafs` (N, 2, 3): LAFOrienter's output, the final LAFs;
- `descriptors` (N, 128) f16: HardNet's descriptors (the module's output);
- `aff_patches`, `ori_patches`, `hardnet_patches` (8, 32, 32): the input patches of AffNet (upright
  frames of det_lafs), OriNet (aff_lafs) and HardNet (lafs) for keypoints 0..8;
- `image_size` (2,) = [W, H].
The staged computation is asserted equal to the module's own forward.

Usage: $REFENV/bin/python scripts/make_affnet_hardnet_fixtures.py --openglue-src DIR
       (DIR: `git archive HEAD models` of ucuapps/OpenGlue extracted; byte-identical on rerun)
"""
import argparse
import importlib.util
import io
import math
import os
import pickle
import pickletools
import shutil
import struct
import sys
import tempfile
import types
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn as nn
import kornia
import kornia.feature as KF
from kornia.feature.laf import extract_patches_from_pyramid, make_upright
from safetensors.numpy import save_file

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fixtures" / "affnet_hardnet"
WEIGHTS = OUT / "weights"
FILES = {"affnet": "AffNet.pth", "orinet": "OriNet.pth", "hardnet": "checkpoint_liberty_with_aug.pth"}
N_PATCHES = 8
POOL_SHIFT = 521


class StableArgsortNumpy(types.ModuleType):
    """numpy, except that `argsort` is stable: installed as base.py's `np` so that OpenGlue's
    `nms_keypoints` visits keypoints of equal response in OpenCV's order (see the module docs)."""

    def __getattr__(self, name):
        return getattr(np, name)

    @staticmethod
    def argsort(a, *args, **kwargs):
        kwargs.setdefault("kind", "stable")
        return np.argsort(a, *args, **kwargs)


def upstream_module(src):
    """OpenGlue's DoGOpenCVAffNetHardNet and its base module, loaded from the checkout as a package."""
    pkg_dir = Path(src) / "models" / "features" / "opencv"
    pkg = types.ModuleType("og_opencv")
    pkg.__path__ = [str(pkg_dir)]
    sys.modules["og_opencv"] = pkg
    mods = {}
    for name in ["base", "dog_affnet_harnet"]:
        spec = importlib.util.spec_from_file_location(f"og_opencv.{name}", pkg_dir / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[f"og_opencv.{name}"] = mod
        spec.loader.exec_module(mod)
        mods[name] = mod
    return mods["dog_affnet_harnet"].DoGOpenCVAffNetHardNet, mods["base"]


def load_gray(path):
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2GRAY)


def photos():
    coffee = load_gray(ROOT / "fixtures" / "sift" / "coffee.png")
    camera = cv2.resize(load_gray(ROOT / "fixtures" / "sift" / "camera.png"), (256, 256), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(OUT / "camera_256.png"), camera)
    back = load_gray(OUT / "camera_256.png")
    assert (back == camera).all()
    return [("coffee", coffee), ("camera_256", camera)]


def to_tensor(gray):
    """What extract_features.py feeds the module: (1, 1, H, W) float32 in [0, 1]."""
    return (torch.FloatTensor(gray) / 255.0).unsqueeze(0).unsqueeze(0)


def calibrate(features, patches, gen, final):
    """Sets every layer of a kornia patch network (`features`, an nn.Sequential) layer by layer.

    Convolutions: He-normal. BatchNorm: running statistics from the statistics of its input on
    `patches`, perturbed. `final(conv, pre)` sets the last convolution from its output `pre` on the
    patches. Returns the state dict in the published structure (no num_batches_tracked).
    """
    x = patches
    layers = list(features.children())
    convs = [i for i, m in enumerate(layers) if isinstance(m, nn.Conv2d)]
    with torch.no_grad():
        for i, m in enumerate(layers):
            if isinstance(m, nn.Conv2d):
                fan_in = m.in_channels * m.kernel_size[0] * m.kernel_size[1]
                m.weight.copy_(torch.randn(m.weight.shape, generator=gen) * math.sqrt(2.0 / fan_in))
                if m.bias is not None:
                    m.bias.zero_()
                if i == convs[-1] and final is not None:
                    final(m, x)
            elif isinstance(m, nn.BatchNorm2d):
                mu = x.mean(dim=(0, 2, 3))
                sd = x.std(dim=(0, 2, 3))
                m.running_mean.copy_(mu + 0.5 * sd * torch.randn(mu.shape, generator=gen))
                m.running_var.copy_((sd * torch.exp(0.3 * torch.randn(sd.shape, generator=gen))) ** 2)
            x = m(x)
    sd = OrderedDict()
    for k, v in features.state_dict().items():
        if not k.endswith("num_batches_tracked"):
            sd["features." + k] = v.detach().clone()
    return sd


def make_weights(img, lafs, gen):
    """Random AffNet, OriNet and HardNet weights, written to WEIGHTS in the published format."""
    affnet = KF.LAFAffNetShapeEstimator(False).eval()
    orinet = KF.OriNet(False).eval()
    hardnet = KF.HardNet(False).eval()
    with torch.no_grad():
        patches = extract_patches_from_pyramid(img, make_upright(lafs), 32, True)[0]
    p_aff = affnet._normalize_input(patches)
    p_ori = orinet._normalize_input(patches)
    p_hn = hardnet._normalize_input(patches)

    def aff_final(conv, x):
        conv.weight.mul_((0.3 / conv(x).std(dim=(0, 2, 3))).view(-1, 1, 1, 1))
        conv.bias.copy_(0.1 * torch.randn(conv.bias.shape, generator=gen) - conv(x).mean(dim=(0, 2, 3)))

    def ori_final(conv, x):
        conv.weight.mul_((1.0 / conv(x).std(dim=(0, 2, 3))).view(-1, 1, 1, 1))
        conv.bias.copy_(-conv(x).mean(dim=(0, 2, 3)))

    sds = {}
    for name, net, p, final in [("affnet", affnet, p_aff, aff_final), ("orinet", orinet, p_ori, ori_final)]:
        sds[name] = calibrate(net.features, p, gen, final)
    sd = calibrate(hardnet.features, p_hn, gen, None)
    # HardNet's 8x8 convolution as an overlapping strided view of a pool (see the module docs).
    w = sd["features.19.weight"]
    o, c, kh, kw = w.shape
    pool = torch.randn((o - 1) * POOL_SHIFT + c * kh * kw, generator=gen) * math.sqrt(2.0 / (c * kh * kw))
    view = pool.as_strided((o, c, kh, kw), (POOL_SHIFT, kh * kw, kw, 1))
    sd["features.19.weight"] = view
    # Recalibrate the last BatchNorm for the pooled weight.
    with torch.no_grad():
        hardnet.features[19].weight.copy_(view)
        x = p_hn
        for m in list(hardnet.features.children())[:20]:
            x = m(x)
        mu, s = x.mean(dim=(0, 2, 3)), x.std(dim=(0, 2, 3))
        sd["features.20.running_mean"] = mu + 0.5 * s * torch.randn(mu.shape, generator=gen)
        sd["features.20.running_var"] = (s * torch.exp(0.3 * torch.randn(s.shape, generator=gen))) ** 2
    sds["hardnet"] = sd
    WEIGHTS.mkdir(parents=True, exist_ok=True)
    for name, sd in sds.items():
        legacy_save({"epoch": 1, "state_dict": sd}, WEIGHTS / FILES[name])
    return sds


def legacy_save(obj, path):
    """torch.save(obj, _use_new_zipfile_serialization=False), byte-identical on rerun.

    The legacy format names each storage by its memory address (`str(storage._cdata)`) in the main
    pickle and in the key list after it, then writes the storages (an 8-byte count and the bytes)
    in the sorted order of those names. The names are replaced by decimal counters of the same
    width in order of first appearance, and the key list and the storages rewritten in the sorted
    order of the new names; the file loads exactly as before.
    """
    nbytes = {}
    for v in obj["state_dict"].values():
        nbytes[str(v.untyped_storage()._cdata)] = v.untyped_storage().nbytes()
    buf = io.BytesIO()
    torch.save(obj, buf, _use_new_zipfile_serialization=False)
    data = buf.getvalue()
    f = io.BytesIO(data)
    for _ in range(3):  # magic number, protocol version, system info
        for _ in pickletools.genops(f):
            pass
    main_start = f.tell()
    order = []
    for op, arg, _ in pickletools.genops(f):
        if op.name == "BINUNICODE" and arg in nbytes and arg not in order:
            order.append(arg)
    main_end = f.tell()
    keys = pickle.load(f)
    data_start = f.tell()
    assert sorted(order) == keys
    width = len(keys[0])
    rename = {old: str(10 ** (width - 1) + i) for i, old in enumerate(order)}
    assert all(len(k) == width for k in keys)
    main = data[main_start:main_end]
    for old, new in rename.items():
        main = main.replace(b"X" + struct.pack("<I", width) + old.encode(), b"X" + struct.pack("<I", width) + new.encode())
    chunks, pos = {}, data_start
    for old in keys:
        chunks[rename[old]] = data[pos:pos + 8 + nbytes[old]]
        pos += 8 + nbytes[old]
    assert pos == len(data)
    new_keys = sorted(chunks)
    with open(path, "wb") as out:
        out.write(data[:main_start] + main + pickle.dumps(new_keys, protocol=2) + b"".join(chunks[k] for k in new_keys))
    back = torch.load(path, weights_only=True)
    assert back.keys() == obj.keys() and all(torch.equal(back["state_dict"][k], v) for k, v in obj["state_dict"].items())


def check_loaded(model, sds):
    """The module's networks hold exactly the saved weights (kornia loaded them from the hub cache)."""
    nets = {"affnet": model.affnet, "orinet": model.orinet.angle_detector, "hardnet": model.hardnet}
    for name, net in nets.items():
        have = net.state_dict()
        for k, v in sds[name].items():
            assert torch.equal(have[k], v), (name, k)


def stages(model, detect_kpts_opencv, gray):
    from kornia_moons.feature import laf_from_opencv_SIFT_kpts

    img = to_tensor(gray)
    out = {}
    with torch.no_grad():
        image_u8 = (kornia.tensor_to_image(img) * 255).astype(np.uint8)
        assert (image_u8 == gray).all()
        kpts, scores = detect_kpts_opencv(model.features, image_u8, model.nms_radius, model.max_keypoints)
        det = laf_from_opencv_SIFT_kpts(kpts)
        aff_raw = []
        h = model.affnet.features.register_forward_hook(lambda m, i, o: aff_raw.append(o.view(-1, 3)))
        aff = model.affnet(det, img)
        h.remove()
        ori_raw = []
        h = model.orinet.angle_detector.register_forward_hook(lambda m, i, o: ori_raw.append(o.view(-1)))
        lafs = model.orinet(aff, img)
        h.remove()
        patches = extract_patches_from_pyramid(img, lafs, PS=32)
        desc = model.hardnet(patches.view(-1, 1, 32, 32)).view(1, -1, 128)
        m_lafs, m_scores, m_desc = model(img)
        assert torch.equal(m_lafs, lafs) and torch.equal(m_desc, desc)
        assert np.array_equal(m_scores[0].numpy(), scores)
        k = N_PATCHES
        out["aff_patches"] = extract_patches_from_pyramid(img, make_upright(det[:, :k]), 32, True)[0, :, 0]
        out["ori_patches"] = extract_patches_from_pyramid(img, aff[:, :k], 32)[0, :, 0]
        out["hardnet_patches"] = patches[0, :k, 0]
    out.update(
        det_lafs=det[0],
        responses=torch.from_numpy(scores),
        affnet_out=aff_raw[0],
        aff_lafs=aff[0],
        orinet_angle=ori_raw[0],
        lafs=lafs[0],
    )
    t = {k: v.numpy().astype(np.float32) for k, v in out.items()}
    t["descriptors"] = desc[0].numpy().astype(np.float16)
    t["image_size"] = np.array([gray.shape[1], gray.shape[0]], dtype=np.int64)
    return t, img, det


def tie_changes(own_lafs, own_scores, t):
    """With numpy's default (unstable) argsort the module keeps the same keypoint centres and
    responses; only which of a keypoint's OpenCV copies (one per orientation peak) survives NMS can
    differ. Returns how many keypoints differ."""
    key = lambda lafs, s: sorted(zip(lafs[:, 0, 2].tolist(), lafs[:, 1, 2].tolist(), s.tolist()))
    assert key(own_lafs, own_scores) == key(t["lafs"], t["responses"])
    ours = {(l[0, 2], l[1, 2]): l for l in t["lafs"]}
    return sum(not np.allclose(ours[(l[0, 2], l[1, 2])], l, atol=1e-3) for l in own_lafs)


def report(name, t):
    a = t["affnet_out"]
    ang = t["orinet_angle"]
    hist = np.histogram(ang, bins=8, range=(-math.pi, math.pi))[0]
    det, aff = t["det_lafs"], t["aff_lafs"]

    def anis(l):
        s = np.linalg.svd(l[:, :, :2], compute_uv=False)
        return s[:, 0] / s[:, 1]

    print(f"{name}: {len(ang)} keypoints; AffNet out mean {a.mean(0).round(3)} std {a.std(0).round(3)}; "
          f"axis ratio after AffNet median {np.median(anis(aff)):.3f} p90 {np.percentile(anis(aff), 90):.3f} "
          f"(before {np.median(anis(det)):.3f}); OriNet angle std {ang.std():.3f} rad, 8-bin histogram {hist.tolist()}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--openglue-src", default=os.environ.get("OPENGLUE_SRC"),
                    help="extracted ucuapps/OpenGlue checkout (default: $OPENGLUE_SRC)")
    args = ap.parse_args()
    if not args.openglue_src:
        ap.error("pass --openglue-src or set OPENGLUE_SRC")
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    DoGOpenCVAffNetHardNet, base = upstream_module(args.openglue_src)
    detect_kpts_opencv = base.detect_kpts_opencv
    from kornia_moons.feature import laf_from_opencv_SIFT_kpts

    gen = torch.Generator().manual_seed(20240607)
    imgs = photos()
    # Calibration patches: the first photo's detections.
    name0, gray0 = imgs[0]
    sift = cv2.SIFT_create(contrastThreshold=-10000, edgeThreshold=-10000)
    kpts, _ = detect_kpts_opencv(sift, gray0, 4.5, 2048)
    sds = make_weights(to_tensor(gray0), laf_from_opencv_SIFT_kpts(kpts), gen)

    hub = tempfile.mkdtemp()
    try:
        os.makedirs(os.path.join(hub, "checkpoints"))
        for f in FILES.values():
            shutil.copy(WEIGHTS / f, os.path.join(hub, "checkpoints", f))
        torch.hub.set_dir(hub)
        model = DoGOpenCVAffNetHardNet(max_keypoints=2048, nms_diameter=9.0).eval()
    finally:
        shutil.rmtree(hub)
    check_loaded(model, sds)
    for name, gray in imgs:
        # OpenGlue's own tie order first, to count the keypoints it changes.
        with torch.no_grad():
            own, own_scores, _ = model(to_tensor(gray))
        base.np = StableArgsortNumpy("numpy_stable_argsort")
        t, _, _ = stages(model, detect_kpts_opencv, gray)
        base.np = np
        ties = tie_changes(own[0].numpy(), own_scores[0].numpy(), t)
        report(name, t)
        print(f"  np.argsort's own tie order changes the orientation of {ties} keypoints (same centres and responses)")
        save_file(t, str(OUT / f"{name}.safetensors"), metadata={"kornia": kornia.__version__})


if __name__ == "__main__":
    sys.exit(main())
