#!/usr/bin/env python3
"""Golden fixtures for SuperPoint (tests/features_superpoint.rs).

What is reproduced: OpenGlue's models/features/superpoint/model.py, both networks, imported from an
extracted OpenGlue checkout (``--openglue-src`` or $OPENGLUE_SRC; it needs models/features only:
``git -C <mirror> archive HEAD models/features | tar -x -C $OPENGLUE_SRC``):

- `SuperPointNet` (MagicLeap's architecture; weights: a plain state dict, `superpoint_v1.pth`);
- `SuperPointNetBn` (pytorch-superpoint's batch-norm variant; weights: that project's
  `.pth.tar` checkpoint, the state dict under `model_state_dict` with its own key names, renamed by
  `SuperPointNetBn.rename_weights_keys`).

Both are run as OpenGlue's config/features/superpoint_*.yaml configure them (max_keypoints 2048,
nms_kernel 9, remove_borders_size 4, keypoint_threshold 0.005) and once more with max_keypoints 256
(so that top-k selection is exercised), on the input OpenGlue's extract_features.py makes:
cv2 8-bit grey, ``torch.FloatTensor(image) / 255.`` (a float32 division), shape (1, 1, H, W).

Weights (random, seeded, written in the legacy torch < 1.6 format of the published files,
``_use_new_zipfile_serialization=False``, float32 storages):

- fixtures/superpoint/superpoint_v1.pth: the MagicLeap state dict (OrderedDict, keys `conv1a.weight`...);
- fixtures/superpoint/superpoint_bn.pth.tar: ``{"n_iter", "model_state_dict", "optimizer_state_dict",
  "loss"}`` as pytorch-superpoint's Train_model_frontend.saveModel writes it, the state dict under
  that project's names (`inc.conv.conv.0.weight`, `down1.mpconv.1.conv.3.weight`, `bnPa.running_var`...)
  and a fresh Adam's optimizer state. Both files are loaded back through OpenGlue's own `weights=`
  path (strict), so the fixture is what OpenGlue computes from these exact files.

PyTorch's default initialisation shrinks the activations layer after layer, and a random SuperPoint's
heat map is then flat (every score close to 1/65), so that top-k is decided by rounding. Instead:
He-normal weights (kaiming_normal_, fan_in, relu gain) rounded to a power-of-two grid of about
1/16 of their standard deviation (the files stay git-compressible: gzip takes each to ~1.5 MB; the
rounding does not change what the fixtures test), biases N(0, 0.05); the detector head is sharpened
(SHARPEN, DUSTBIN below: convPb's weights scaled and the dustbin logit raised, so that most cells
are flat with a few peaked ones) and the batch-norm buffers and affine parameters are random
(running_mean N(0, 0.3), running_var U(0.5, 2), weight U(0.5, 1.5), bias N(0, 0.1)) so that every
one of them matters. With this initialisation the encoder's activations keep a standard deviation of
about 0.3-0.6 from stage to stage (measured on camera while the constants were chosen).

Measured score spread (printed by this script: heat-map quantiles 50 / 99 / 99.9 % and maximum, then
the points left after NMS, threshold and border removal, and how many max_keypoints=2048 keeps):
    magicleap camera       0.0000 0.0288 0.1574 0.7037  -> 2525 points; kept 2048
    magicleap coffee_crop  0.0000 0.0128 0.0944 0.5060  -> 1192 points; kept 1192
    bn        camera       0.0000 0.0194 0.0776 0.4272  -> 3531 points; kept 2048
    bn        coffee_crop  0.0000 0.0054 0.0633 0.7678  -> 1553 points; kept 1553
so both the top-k path (camera) and the all-points path (coffee_crop) of OpenGlue are exercised.

Images: fixtures/sift/camera.png (512x512, grey PNG: decoded exactly by the Rust test) and
fixtures/sift/coffee.png cropped to rows 2..399, columns 3..598 (397x595, so neither side is a multiple
of 8: the network floors H/8 and W/8 and the score map is (8*floor(H/8), 8*floor(W/8))).

Per (variant, image), fixtures/superpoint/<variant>_<image>.safetensors holds (CPU, float32, 1 thread):
- `image_size` (2,) i64 [W, H]; `crop` (4,) i64 [y0, x0, h, w] of the image used;
- `heat_crops` (3, 32, 32) f32: the score map after softmax and depth-to-space (before NMS), crops at
  the top-left corner, the centre (origin = ((Hs-32)/2, (Ws-32)/2) floored to multiples of 8) and the
  bottom-right corner of the (Hs, Ws) score map; `heat_stats` (3,) f64: sum, sum of squares, max;
- `desc_crops` (2, D, 4, 4) f32: the L2-normalised coarse descriptor map at coarse origin (0, 0) and
  at the bottom-right corner; `desc_stats` (2,) f64: sum and sum of squares of the whole map;
- `keypoints` (N, 2) f32 (x, y), `scores` (N,) f32, in OpenGlue's order (row-major when fewer than
  max_keypoints survive, else torch.topk's order), `lafs` (N, 2, 3) f32;
- `desc_every8` (ceil(N/8), D) f16: the final descriptors of keypoints 0, 8, 16, ...;
- `top256_keypoints` (256, 2) f32, `top256_scores` (256,) f32: the same with max_keypoints 256.

Usage: $REFENV/bin/python scripts/make_superpoint_fixtures.py --openglue-src $OPENGLUE_SRC
(byte-identical on rerun).
"""
import argparse
import collections
import io
import os
import pickle
import pickletools
import struct
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn as nn
from safetensors.numpy import save_file

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fixtures" / "superpoint"
PARAMS = dict(max_keypoints=2048, descriptor_dim=256, nms_kernel=9, remove_borders_size=4, keypoint_threshold=0.005)
# Detector-head sharpening per variant: convPb's weights are multiplied by SHARPEN and DUSTBIN is added
# to the dustbin logit (convPb's last bias for MagicLeap, bnPb's last bias for the batch-norm variant).
SHARPEN = {False: 3.5, True: 5.0}
DUSTBIN = {False: 12.5, True: 13.0}
IMAGES = {
    # name: (file under fixtures/sift, crop (y0, x0, h, w) or None)
    "camera": ("camera.png", None),
    "coffee_crop": ("coffee.png", (2, 3, 397, 595)),
}

# OpenGlue's rename (SuperPointNetBn.rename_weights_keys) inverted: OpenGlue name -> pytorch-superpoint name.
PSP_NAMES = {
    "conv1a": "inc.conv.conv.0", "bn1a": "inc.conv.conv.1", "conv1b": "inc.conv.conv.3", "bn1b": "inc.conv.conv.4",
}
for i, d in [(2, 1), (3, 2), (4, 3)]:
    PSP_NAMES.update({
        f"conv{i}a": f"down{d}.mpconv.1.conv.0", f"bn{i}a": f"down{d}.mpconv.1.conv.1",
        f"conv{i}b": f"down{d}.mpconv.1.conv.3", f"bn{i}b": f"down{d}.mpconv.1.conv.4",
    })


def import_openglue(src):
    src = Path(src).resolve()
    if not (src / "models" / "features" / "superpoint" / "model.py").exists():
        sys.exit(f"{src}: no models/features/superpoint/model.py; extract OpenGlue there "
                 "(git -C <mirror> archive HEAD models/features | tar -x -C DIR)")
    sys.path.insert(0, str(src))
    from models.features.superpoint.model import SuperPointNet, SuperPointNetBn
    return SuperPointNet, SuperPointNetBn


def quantise(w):
    """Round to a power-of-two grid of about std/16."""
    step = 2.0 ** np.round(np.log2(float(w.std()) / 16.0))
    return torch.round(w / step) * step


def randomise(net, g, bn):
    with torch.no_grad():
        for name, m in net.named_modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu", generator=g)
                m.weight.copy_(quantise(m.weight))
                m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.05)
                if name == "convPb":
                    m.weight.mul_(SHARPEN[bn])
                    if not bn:
                        m.bias[-1] += DUSTBIN[bn]
            elif isinstance(m, nn.BatchNorm2d):
                c = m.num_features
                m.running_mean.copy_(torch.randn(c, generator=g) * 0.3)
                m.running_var.copy_(torch.rand(c, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(c, generator=g) + 0.5)
                m.bias.copy_(torch.randn(c, generator=g) * 0.1)
                m.num_batches_tracked.fill_(170000)
                if name == "bnPb":
                    m.bias[-1] += DUSTBIN[bn]
    assert bn == any(isinstance(m, nn.BatchNorm2d) for m in net.modules())


def legacy_save(obj, path):
    """torch.save in the legacy format, with the storage keys made reproducible.

    The legacy format names each storage by its memory address (`str(storage._cdata)`) in the main
    pickle and in the list of keys that follows it, then writes the raw storages (an 8-byte element
    count and the bytes) in the sorted order of the keys. Here each key is renamed to a decimal
    string of the same width numbered in the order the storages first appear in the main pickle, and
    the key list and the storages are rewritten in the sorted order of the new names, so that the
    file is byte-identical on rerun and loads the same.
    """
    nbytes = {}

    def walk(o):
        if isinstance(o, torch.Tensor):
            st = o.untyped_storage()
            nbytes[str(st._cdata)] = st.nbytes()
        elif isinstance(o, dict):
            for v in o.values():
                walk(v)
        elif isinstance(o, (list, tuple)):
            for v in o:
                walk(v)

    walk(obj)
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
    assert sorted(order) == keys and data[main_end:data_start] == pickle.dumps(keys, protocol=2)
    width = len(keys[0])
    rename = {old: str(10 ** (width - 1) + i) for i, old in enumerate(order)}
    assert all(len(k) == width and len(v) == width for k, v in rename.items()), rename
    main = data[main_start:main_end]
    pat = lambda k: b"X" + struct.pack("<I", len(k)) + k.encode()
    for old, new in rename.items():
        main = main.replace(pat(old), pat(new))
    chunks, pos = {}, data_start
    for old in keys:
        n = 8 + nbytes[old]
        chunks[rename[old]] = data[pos:pos + n]
        pos += n
    assert pos == len(data)
    new_keys = sorted(chunks)
    with open(path, "wb") as out:
        out.write(data[:main_start] + main + pickle.dumps(new_keys, protocol=2))
        for k in new_keys:
            out.write(chunks[k])


def save_magicleap(net, path):
    sd = collections.OrderedDict((k, v.clone()) for k, v in net.state_dict().items())
    legacy_save(sd, path)


# pytorch-superpoint's module order (SuperPointNet_gauss2: inc, down1..3, then the heads).
PSP_ORDER = ["conv1a", "bn1a", "conv1b", "bn1b", "conv2a", "bn2a", "conv2b", "bn2b", "conv3a", "bn3a", "conv3b",
             "bn3b", "conv4a", "bn4a", "conv4b", "bn4b", "convPa", "bnPa", "convPb", "bnPb", "convDa", "bnDa",
             "convDb", "bnDb"]


def save_bn(net, path):
    sd = collections.OrderedDict()
    items = sorted(net.state_dict().items(), key=lambda kv: PSP_ORDER.index(kv[0].partition(".")[0]))
    for k, v in items:
        mod, _, leaf = k.partition(".")
        sd[f"{PSP_NAMES.get(mod, mod)}.{leaf}"] = v.clone()
    opt = torch.optim.Adam(net.parameters(), lr=1e-4, betas=(0.9, 0.999))
    ckpt = {"n_iter": 170001, "model_state_dict": sd, "optimizer_state_dict": opt.state_dict(),
            "loss": torch.tensor(0.75)}
    legacy_save(ckpt, path)


def load_image(name):
    file, crop = IMAGES[name]
    gray = cv2.cvtColor(cv2.imread(str(ROOT / "fixtures" / "sift" / file)), cv2.COLOR_BGR2GRAY)
    if crop is None:
        crop = (0, 0, gray.shape[0], gray.shape[1])
    y0, x0, h, w = crop
    gray = np.ascontiguousarray(gray[y0:y0 + h, x0:x0 + w])
    return (torch.FloatTensor(gray) / 255.).unsqueeze(0).unsqueeze(0), crop


def heat_map(net, img):
    """The forward up to the (Hs, Ws) score map, as model.py's forward computes it before nms2d."""
    desc, scores = net._forward_layers(img)
    b, _, h, w = scores.shape
    scores = scores.permute(0, 2, 3, 1).reshape(b, h, w, 8, 8)
    scores = scores.permute(0, 1, 3, 2, 4).reshape(b, h * 8, w * 8)
    return desc[0], scores[0]


def crops(heat, desc):
    hs, ws = heat.shape
    c = 32
    cy, cx = (hs - c) // 2 // 8 * 8, (ws - c) // 2 // 8 * 8
    hc = np.stack([heat[:c, :c], heat[cy:cy + c, cx:cx + c], heat[hs - c:, ws - c:]]).astype(np.float32)
    _, h, w = desc.shape
    dc = np.stack([desc[:, :4, :4], desc[:, h - 4:, w - 4:]]).astype(np.float32)
    h64, d64 = heat.astype(np.float64), desc.astype(np.float64)
    return {
        "heat_crops": hc,
        "heat_stats": np.array([h64.sum(), (h64 * h64).sum(), h64.max()]),
        "desc_crops": dc,
        "desc_stats": np.array([d64.sum(), (d64 * d64).sum()]),
    }


def run(net, img, max_keypoints):
    net.max_keypoints = max_keypoints
    lafs, scores, desc = net(img)
    return lafs[0].numpy(), scores[0].numpy(), desc[0].numpy()


def points_after_nms(heat):
    from kornia.geometry.subpix import nms2d
    s = nms2d(torch.from_numpy(heat)[None, None], (9, 9))[0, 0]
    k = torch.nonzero(s > PARAMS["keypoint_threshold"])
    hs, ws = heat.shape
    b = PARAMS["remove_borders_size"]
    inside = (k[:, 0] >= b) & (k[:, 0] < hs - b) & (k[:, 1] >= b) & (k[:, 1] < ws - b)
    return int(inside.sum())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--openglue-src", default=os.environ.get("OPENGLUE_SRC"),
                    help="extracted OpenGlue checkout (default: $OPENGLUE_SRC)")
    args = ap.parse_args()
    if not args.openglue_src:
        sys.exit("pass --openglue-src DIR or set OPENGLUE_SRC (an extracted OpenGlue checkout)")
    SuperPointNet, SuperPointNetBn = import_openglue(args.openglue_src)
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)

    variants = {
        "magicleap": (SuperPointNet, False, "superpoint_v1.pth", save_magicleap),
        "bn": (SuperPointNetBn, True, "superpoint_bn.pth.tar", save_bn),
    }
    for seed, (variant, (cls, bn, file, save)) in enumerate(variants.items()):
        g = torch.Generator().manual_seed(1000 + seed)
        net = cls(**PARAMS).eval()
        randomise(net, g, bn)
        save(net, OUT / file)
        # Load the file back through OpenGlue's own loader (strict), so that the fixtures come from it.
        net = cls(**PARAMS, weights=str(OUT / file)).eval()
        for name in IMAGES:
            img, crop = load_image(name)
            with torch.inference_mode():
                desc, heat = heat_map(net, img)
                t = crops(heat.numpy(), desc.numpy())
                lafs, scores, descs = run(net, img, PARAMS["max_keypoints"])
                top_lafs, top_scores, _ = run(net, img, 256)
            h = heat.numpy()
            q = np.quantile(h, [0.5, 0.99, 0.999])
            print(f"{variant:9} {name:12} {q[0]:.4f} {q[1]:.4f} {q[2]:.4f} {h.max():.4f}  -> "
                  f"{points_after_nms(h)} points; kept {len(scores)}")
            assert np.allclose(lafs[:, :, :2], np.eye(2, dtype=np.float32))
            t.update({
                "image_size": np.array([img.shape[3], img.shape[2]], dtype=np.int64),
                "crop": np.array(crop, dtype=np.int64),
                "keypoints": np.ascontiguousarray(lafs[:, :, 2]).astype(np.float32),
                "scores": scores.astype(np.float32),
                "lafs": lafs.astype(np.float32),
                "desc_every8": np.ascontiguousarray(descs[::8]).astype(np.float16),
                "top256_keypoints": np.ascontiguousarray(top_lafs[:, :, 2]).astype(np.float32),
                "top256_scores": top_scores.astype(np.float32),
            })
            save_file(t, str(OUT / f"{variant}_{name}.safetensors"),
                      metadata={"reference": f"torch {torch.__version__}, weights {file}"})
    total = sum(p.stat().st_size for p in OUT.iterdir())
    print(f"fixtures/superpoint: {total / 1e6:.2f} MB")


if __name__ == "__main__":
    sys.exit(main())
