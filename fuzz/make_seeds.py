#!/usr/bin/env python3
"""Writes the fuzz targets' seed corpora, fuzz/corpus/<target>/: small valid inputs, from the
repository's fixtures where a small one exists, else made here.

    python3 fuzz/make_seeds.py        # images need numpy and opencv-python-headless (cv2)

Everything except the images uses the standard library only. The seeds are committed; rerun this
only to change them (the output is deterministic).
"""

import json
import shutil
import struct
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT / "fuzz" / "corpus"


def out(target, name, data):
    d = CORPUS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data if isinstance(data, bytes) else data.encode())


def safetensors(tensors, metadata=None):
    """tensors: {name: (dtype, shape, raw bytes)} -> the safetensors file."""
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        dtype, shape, raw = tensors[name]
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    if metadata:
        header["__metadata__"] = metadata
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + b"".join(blobs)


def f32(shape, start=0.0, step=0.125):
    n = 1
    for s in shape:
        n *= s
    return ("F32", list(shape), struct.pack(f"<{n}f", *[start + step * i for i in range(n)]))


def tiny_model(d, stages, hidden, side_in, residual, favor_cols=None):
    """A complete OpenGlue state dict (key names and shapes as `MatcherConfig::expected_keys`)."""
    t = {}

    def conv(p, i, o):
        t[f"{p}.weight"] = f32([o, i, 1], -0.5, 1.0 / (o * i + 1))
        t[f"{p}.bias"] = f32([o], 0.01, 0.01)

    def bn(p, c):
        t[f"{p}.weight"] = f32([c], 1.0, 0.0)
        t[f"{p}.bias"] = f32([c], 0.0, 0.0)
        t[f"{p}.running_mean"] = f32([c], 0.0, 0.01)
        t[f"{p}.running_var"] = f32([c], 1.0, 0.0)
        t[f"{p}.num_batches_tracked"] = ("I64", [], struct.pack("<q", 100))

    widths = [side_in] + hidden + [d]
    for layer in range(1, len(widths)):
        conv(f"positional_encoding.encoder.{3 * (layer - 1)}", widths[layer - 1], widths[layer])
        if layer + 1 < len(widths):
            bn(f"positional_encoding.encoder.{3 * (layer - 1) + 2}", widths[layer])
    for layer in range(2 * stages):
        p = f"attention_gnn.layers.{layer}.module"
        for n in ["in_proj_q", "in_proj_k", "in_proj_v", "out_proj"]:
            conv(f"{p}.mha.{n}", d, d)
        if favor_cols:
            t[f"{p}.mha.attention_func.projection_matrix"] = f32([2 * favor_cols, favor_cols], -1.0, 0.1)
        conv(f"{p}.fc.0", 2 * d, 2 * d)
        bn(f"{p}.fc.2", 2 * d)
        conv(f"{p}.fc.3", 2 * d, d)
    conv("linear_proj", d, d)
    if residual:
        t["mix_coefs"] = f32([d, 1], -1.0, 0.5)
    t["dustbin_score"] = f32([], 1.0)
    return t


def config(d, stages, heads, attention, residual, side_info, hidden, **extra):
    c = {
        "descriptor_dim": d,
        "num_stages": stages,
        "num_heads": heads,
        "attention": attention,
        "use_offset": False,
        "residual": residual,
        "side_info": side_info,
        "encoder_hidden": hidden,
        "log_response": False,
        "sinkhorn_iters": 20,
        "sinkhorn_reg": 1.0,
        "match_threshold": 0.2,
    }
    c.update(extra)
    return json.dumps(c)


def main():
    if CORPUS.exists():
        shutil.rmtree(CORPUS)

    # torch_checkpoint: the torch reader's own fixtures (.pth state dicts, Lightning .ckpt), 4-14 KB.
    for f in sorted((ROOT / "fixtures/weights/torch_io").iterdir()):
        if f.suffix in (".pth", ".ckpt"):
            out("torch_checkpoint", f.name, f.read_bytes())
    # ... and legacy-format (non-zip) files, 0.6-3 KB; not whole_module.pth, which is refused.
    for name in ("plain.pth", "old_style.pth", "storage_views.pth", "model_state_dict.pth.tar"):
        out("torch_checkpoint", "legacy_" + name, (ROOT / "fixtures/weights/torch_legacy" / name).read_bytes())

    # safetensors_weights: small matchers with and without a stored config, and other dtypes.
    softmax = config(4, 1, 2, "softmax", True, "scale", [2])
    out("safetensors_weights", "softmax_d4_stored_config.safetensors",
        safetensors(tiny_model(4, 1, [2], 4, True), {"openglue_config": softmax, "format": "openglue-rs matcher weights"}))
    out("safetensors_weights", "favor_d4_no_config.safetensors", safetensors(tiny_model(4, 1, [2], 5, False, favor_cols=2)))
    out("safetensors_weights", "plain_d2_no_stages.safetensors", safetensors(tiny_model(2, 0, [], 3, False)))
    out("safetensors_weights", "dtypes.safetensors", safetensors({
        "a_f64": ("F64", [2], struct.pack("<2d", 1.5, -2.0)),
        "b_f16": ("F16", [2, 1], struct.pack("<2H", 0x3C00, 0xC000)),
        "c_bf16": ("BF16", [1], struct.pack("<H", 0x3F80)),
        "d_i64": ("I64", [], struct.pack("<q", 7)),
        "e_i32": ("I32", [0, 3], b""),
        "f_u8": ("U8", [3], bytes([0, 1, 255])),
        "g_bool": ("BOOL", [2], bytes([0, 1])),
    }))

    # features_file: the matcher fixtures' smallest features files (0, 1 and 4 keypoints).
    for case, f in [("empty_m0_n0", "features0"), ("single_m1_n1", "features0"), ("empty_m4_n0", "features0")]:
        out("features_file", f"{case}_{f}.safetensors", (ROOT / f"fixtures/matcher/{case}/{f}.safetensors").read_bytes())

    # model_config: the default model's stored config and ones fitting the small models checked against.
    meta = json.loads((ROOT / "fixtures/models/default.safetensors").read_bytes()[8:][: struct.unpack(
        "<Q", (ROOT / "fixtures/models/default.safetensors").read_bytes()[:8])[0]])["__metadata__"]
    out("model_config", "default_model.json", meta["openglue_config"])
    out("model_config", "d4_softmax.json", softmax)
    out("model_config", "d4_favor.json", config(4, 1, 2, "favor_relu", False, "scale", [2], match_threshold=0.5))
    out("model_config", "d4_plain_minimal.json",
        '{"descriptor_dim":4,"num_stages":0,"num_heads":1,"attention":"linear","use_offset":true,'
        '"residual":false,"side_info":"none","encoder_hidden":[]}')

    # correspondences_csv
    out("correspondences_csv", "header_crlf.csv", "x0,y0,x1,y1\r\n10,20,11.5,19\r\n\r\n-3e2, 4 ,5,6\r\n")
    out("correspondences_csv", "bom_no_header.csv", "\ufeff1,2,3,4\n5,6,7,8\n0.5,0.25,1e-3,2E2\n")

    # batch_jsonl
    out("batch_jsonl", "two_problems.jsonl",
        '{"x0": [[1, 2], [3.5, 4]], "x1": [[2, 2], [4, 4.5]], "k0": [800, 800, 320, 240], '
        '"k1": [700.5, 710, 300, 200], "seed": 3}\n\n'
        '{"x0": [], "x1": [], "note": "no intrinsics"}\r\n')
    out("batch_jsonl", "bom_one_problem.jsonl", '\ufeff{"seed": 18446744073709551615, "x0": [[0,0]], "x1": [[1e-3,-5]]}\n')

    # pairs_file: both formats (a MegaDepth line with 38 tokens and an overlap score).
    k = "500 0 320 0 500 240 0 0 1"
    pose = "0.995004165 0 0.0998334166 0.5 0 1 0 0.02 -0.0998334166 0 0.995004165 -0.3 0 0 0 1"
    out("pairs_file", "plain.txt", "# image pairs\na.png b.png\n\n  sub/c.jpg\td.jpg  \r\n")
    out("pairs_file", "megadepth.txt", f"\ufeffscene/1.jpg scene/2.jpg 0 3 {k} {k} {pose} 0.42\nx.png y.png 1 2 {k} {k} {pose}\n")

    # image_decode: tiny images in every supported format and pixel layout (needs cv2).
    try:
        import cv2
        import numpy as np
    except ImportError:
        print("cv2/numpy missing: image seeds not written")
        return
    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, (6, 8), dtype=np.uint8)
    bgr = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    bgra = rng.integers(0, 256, (4, 4, 4), dtype=np.uint8)
    gray16 = rng.integers(0, 65536, (3, 5), dtype=np.uint16)
    bgr16 = rng.integers(0, 65536, (3, 3, 3), dtype=np.uint16)
    for name, img, params in [
        ("gray8.png", gray, []),
        ("bgr8.png", bgr, []),
        ("bgra8.png", bgra, []),
        ("gray16.png", gray16, []),
        ("bgr16.png", bgr16, []),
        ("gray.jpg", np.repeat(np.repeat(gray, 2, 0), 2, 1), [cv2.IMWRITE_JPEG_QUALITY, 90]),
        ("bgr.jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90]),
        ("gray.pgm", gray, []),
        ("bgr.ppm", bgr, []),
        ("gray8.tiff", gray, []),
        ("bgr8.tiff", bgr, []),
    ]:
        ok, buf = cv2.imencode(Path(name).suffix, img, params)
        assert ok, name
        out("image_decode", name, buf.tobytes())


if __name__ == "__main__":
    main()
