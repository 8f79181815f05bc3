#!/usr/bin/env python3
"""Generate the test files for the Rust torch checkpoint reader (src/nn/weights/torch/).

Run with the reference environment (torch 2.15, pytorch-lightning 2.6.6, omegaconf 2.4):

    $REFENV/bin/python scripts/make_torch_io_fixtures.py

Writes into fixtures/weights/torch_io/:
  * <name>.pth / <name>.ckpt  files written by torch.save (or by a Lightning Trainer), and
  * <name>.json               what the reader must return: every state-dict key with its shape,
                              dtype and values as the hex bit patterns of the f64 widening (exact,
                              independent of any JSON float parser);
  * values_p0..5.pkl          plain pickles (no tensors) of one object with every protocol, and
    values.json               the inert structure the unpickler must build from each.

Everything is seeded and reproducible byte for byte; the files are small (a few KB each). Corrupt variants are made by the Rust
test itself.
"""

import collections
import io
import json
import os
import pickle
import shutil
import struct
import sys
import zipfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fixtures" / "weights" / "torch_io"


def bits(t: torch.Tensor):
    flat = t.detach().to(torch.float64).contiguous().reshape(-1).tolist()
    return [struct.pack(">d", v).hex() for v in flat]


def expected_for(state_dict):
    tensors = {}
    for k, v in state_dict.items():
        if isinstance(v, torch.Tensor):
            tensors[k] = {
                "shape": list(v.shape),
                "dtype": str(v.dtype).replace("torch.", ""),
                "bits": bits(v),
            }
    return {"tensors": tensors}


def write_expected(name, state_dict, extra=None):
    exp = expected_for(state_dict)
    if extra:
        exp.update(extra)
    with open(OUT / f"{name}.json", "w") as f:
        json.dump(exp, f, indent=1, sort_keys=True)
        f.write("\n")


def plain_state_dict():
    g = torch.Generator().manual_seed(1234)
    sd = collections.OrderedDict()
    sd["f32"] = torch.randn(3, 4, generator=g)
    sd["f64"] = torch.randn(2, 3, generator=g, dtype=torch.float64)
    # f16/bf16 with specials: subnormals, signed zero, inf, nan, the largest finite value.
    sd["f16"] = torch.tensor(
        [0.0, -0.0, 1.0, -2.5, 65504.0, 6.0e-8, 1.0e-5, float("inf"), float("-inf"), float("nan")],
        dtype=torch.float16,
    )
    sd["bf16"] = torch.tensor(
        [[1.0, -3.140625], [1.0e-40, 3.0e38], [float("inf"), float("nan")]], dtype=torch.bfloat16
    )
    sd["f32_special"] = torch.tensor(
        [1.0e-45, -1.0e-40, 3.4028234663852886e38, float("-inf"), -0.0], dtype=torch.float32
    )
    sd["i64"] = torch.tensor([0, -1, 2**40 + 7, -(2**53), 2**62 + 1, -(2**63)], dtype=torch.int64)
    sd["i32"] = torch.tensor([[-(2**31), 2**31 - 1], [5, -6]], dtype=torch.int32)
    sd["i16"] = torch.tensor([-32768, 32767, 3], dtype=torch.int16)
    sd["i8"] = torch.tensor([-128, 127, -1], dtype=torch.int8)
    sd["u8"] = torch.tensor([0, 255, 17], dtype=torch.uint8)
    sd["bool"] = torch.tensor([True, False, True, True])
    # torch 2.x writes dtypes without a legacy *Storage class with _rebuild_tensor_v3.
    sd["u16"] = torch.tensor([0, 1, 65535, 4000], dtype=torch.int32).to(torch.uint16)
    # Non-contiguous views: a transpose and a strided slice with an offset.
    base = torch.randn(3, 4, generator=g)
    sd["transposed"] = base.t()
    sd["strided"] = torch.randn(4, 6, generator=g)[1:, ::2]
    # Two tensors sharing one storage at different offsets.
    shared = torch.randn(12, generator=g)
    sd["shared_a"] = shared[2:5]
    sd["shared_b"] = shared[5:11].view(2, 3)
    # Broadcast view: stride 0.
    sd["expanded"] = torch.randn(3, generator=g).expand(2, 3)
    sd["scalar"] = torch.tensor(2.75)
    sd["scalar_i64"] = torch.tensor(7)
    sd["empty"] = torch.zeros(0, 3)
    sd["param"] = torch.nn.Parameter(torch.randn(2, 2, generator=g))
    sd["param_frozen"] = torch.nn.Parameter(torch.randn(3, generator=g), requires_grad=False)
    # A tensor with a Python attribute is written with torch._tensor._rebuild_from_type_v2.
    attr = torch.randn(2, generator=g)
    attr.note = "has state"
    sd["with_attr"] = attr
    # Non-tensor entries are skipped by the reader.
    sd["nested"] = collections.OrderedDict(inner=torch.ones(2), more=collections.OrderedDict(x=torch.zeros(1)))
    sd["an_int"] = 5
    sd["a_str"] = "text"
    sd["a_list"] = [torch.ones(1), 2.5, None]
    return sd


def module_state_dict():
    torch.manual_seed(7)
    m = torch.nn.Sequential(
        torch.nn.Conv1d(3, 4, 1),
        torch.nn.BatchNorm1d(4),
        torch.nn.ReLU(),
        torch.nn.Conv1d(4, 2, 1, bias=False),
    )
    m.train()
    m(torch.randn(5, 3, 6))  # update running stats and num_batches_tracked
    # Module.state_dict() is an OrderedDict carrying a `_metadata` attribute (pickled via BUILD).
    return m.state_dict()


def byteswapped_copy(src: Path, dst: Path, new_prefix: str):
    """Rewrite a torch zip with Python's zipfile (no data descriptors, different prefix) and
    byteorder 'big', byte-swapping every storage according to its element type."""
    with zipfile.ZipFile(src) as z:
        names = z.namelist()
        pkl_name = [n for n in names if n.endswith("/data.pkl")][0]
        prefix = pkl_name[: -len("data.pkl")]
        pkl = z.read(pkl_name)

        storage_types = {}

        class Any:
            def __init__(self, *a, **k):
                pass

            def __setitem__(self, k, v):
                pass

            def __setstate__(self, s):
                pass

        class Probe(pickle.Unpickler):
            def find_class(self, module, name):
                if name.endswith("Storage"):
                    return name
                if (module, name) == ("collections", "OrderedDict"):
                    return collections.OrderedDict
                return lambda *a, **k: Any()

            def persistent_load(self, pid):
                storage_types[pid[2]] = pid[1]
                return None

        Probe(io.BytesIO(pkl)).load()
        sizes = {"DoubleStorage": 8, "FloatStorage": 4, "HalfStorage": 2, "BFloat16Storage": 2,
                 "LongStorage": 8, "IntStorage": 4, "ShortStorage": 2, "CharStorage": 1,
                 "ByteStorage": 1, "BoolStorage": 1, "UntypedStorage": 1}
        with zipfile.ZipFile(dst, "w", compression=zipfile.ZIP_STORED) as out:
            for n in names:
                data = z.read(n)
                rel = n[len(prefix):]
                if rel == "byteorder":
                    data = b"big"
                elif rel.startswith("data/"):
                    size = sizes[storage_types[rel[len("data/"):]]]
                    data = b"".join(data[i:i + size][::-1] for i in range(0, len(data), size))
                # A fixed timestamp keeps the file reproducible.
                info = zipfile.ZipInfo(new_prefix + "/" + rel, date_time=(2020, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_STORED
                out.writestr(info, data)


def lightning_like_checkpoint():
    from omegaconf import DictConfig, ListConfig, OmegaConf

    torch.manual_seed(11)
    model = torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.LayerNorm(3), torch.nn.Linear(3, 2))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=10, gamma=0.5)
    for _ in range(2):
        loss = model(torch.randn(8, 4)).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    state_dict = collections.OrderedDict(("superglue." + k, v) for k, v in model.state_dict().items())
    hp = OmegaConf.create(
        {
            "model": {"descriptor_dim": 3, "layers": ["self", "cross"], "sinkhorn_iterations": 5},
            "data": {"batch_size": 2, "paths": ListConfig(["a", "b"]), "maybe": None},
            "lr": 1e-3,
            "interp": "${lr}",
        }
    )
    ckpt = {
        "epoch": 3,
        "global_step": 42,
        "pytorch-lightning_version": "2.6.6",
        "state_dict": state_dict,
        "loops": {
            "fit_loop": {"state_dict": {}, "epoch_progress": {"total": {"ready": 4, "completed": 3}}},
            "validate_loop": {"batch_progress": {"total": {"ready": 0}}},
        },
        "callbacks": {
            "ModelCheckpoint{'monitor': 'val_loss', 'mode': 'min'}": {
                "monitor": "val_loss",
                "best_model_score": torch.tensor(0.125),
                "best_model_path": "/tmp/epoch=3.ckpt",
                "best_k_models": {"/tmp/epoch=3.ckpt": torch.tensor(0.125)},
            }
        },
        "optimizer_states": [opt.state_dict()],
        "lr_schedulers": [sched.state_dict()],
        "hparams_name": "config",
        "hyper_parameters": {"config": hp, "list_cfg": ListConfig([1, 2, {"k": "v"}]),
                             "nested": DictConfig({"deep": {"deeper": [1.5, True]}}),
                             "big_int": 2**70, "neg_big": -(2**80), "a_set": {1, 2},
                             "frozen": frozenset({"x"}), "raw": b"\x00\x01bytes", "tup": (1, "two", 3.0)},
    }
    return ckpt, state_dict


def lightning_trainer_checkpoint(path: Path):
    """A real Trainer-written checkpoint of a tiny LightningModule (CPU, one short epoch)."""
    import logging
    import tempfile
    import warnings

    import pytorch_lightning as pl
    from omegaconf import OmegaConf

    logging.getLogger("pytorch_lightning").setLevel(logging.ERROR)
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")

    class Tiny(pl.LightningModule):
        def __init__(self, config):
            super().__init__()
            self.save_hyperparameters()
            self.net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 1))
            self.register_buffer("bin_score", torch.tensor(1.0))

        def training_step(self, batch, _):
            x, y = batch
            loss = torch.nn.functional.mse_loss(self.net(x), y)
            self.log("train_loss", loss)
            return loss

        def configure_optimizers(self):
            opt = torch.optim.Adam(self.parameters(), lr=0.01)
            return {"optimizer": opt, "lr_scheduler": torch.optim.lr_scheduler.StepLR(opt, 1)}

    pl.seed_everything(5, verbose=False)
    x = torch.randn(16, 3)
    y = torch.randn(16, 1)
    loader = torch.utils.data.DataLoader(torch.utils.data.TensorDataset(x, y), batch_size=4)
    model = Tiny(OmegaConf.create({"width": 4, "names": ["a", "b"]}))
    # A fixed directory (not a random temporary one): its path ends up in the checkpoint's
    # ModelCheckpoint state, and the fixture should be reproducible byte for byte.
    tmp = Path(tempfile.gettempdir()) / "openglue_torch_io_trainer"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        trainer = pl.Trainer(
            max_epochs=1,
            accelerator="cpu",
            devices=1,
            logger=False,
            enable_checkpointing=True,
            enable_progress_bar=False,
            enable_model_summary=False,
            default_root_dir=tmp,
        )
        trainer.fit(model, loader)
        trainer.save_checkpoint(path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return model.state_dict()


def value_object():
    """Plain Python data covering the opcodes the pickler emits for each protocol."""
    import datetime
    import fractions

    shared = [1, "shared"]
    return {
        "none": None,
        "bools": [True, False],
        "ints": [0, 1, -1, 255, 256, 65535, 65536, -(2**31), 2**31 - 1, 2**31, 2**63 - 1, -(2**63)],
        "big_ints": [2**63, -(2**63) - 1, 2**100, -(2**200)],
        "floats": [0.0, -0.0, 1.5, -2.25e-300, 1e300, 0.1, float("inf"), float("-inf")],
        "strs": ["", "ascii", "caf\u00e9", "\u20ac\U0001F600", "back\\slash", "new\nline", "x" * 300],
        "bytes": [b"", b"\x00\xff raw", b"y" * 300],
        "bytearray": bytearray(b"ba"),
        "tuples": [(), (1,), (1, 2), (1, 2, 3), (1, 2, 3, 4)],
        "nested": {"a": [{"b": ({"c": [[], {}]},)}]},
        "int_keys": {1: "one", -2: "minus two"},
        "tuple_key": {(1, "a"): 2},
        "shared": [shared, shared, {"again": shared}],
        "set": {3},
        "frozenset": frozenset({"f"}),
        "ordered": collections.OrderedDict([("z", 1), ("y", 2)]),
        "date": datetime.date(2020, 1, 2),
        "fraction": fractions.Fraction(1, 3),
        "long_list": list(range(1100)),  # more than one APPENDS batch (1000)
    }


def canon(obj, proto):
    """The structure the Rust unpickler must produce for `obj` pickled with `proto`: what the
    opcodes describe, with every call (REDUCE/NEWOBJ) left as an inert placeholder naming its
    callable. Containers are expanded (shared references appear twice)."""
    import datetime
    import fractions

    if obj is None:
        return {"none": True}
    if isinstance(obj, bool):
        return {"bool": obj}
    if isinstance(obj, int):
        if -(2**63) <= obj < 2**63:
            return {"int": str(obj)}
        return {"bigint": True}
    if isinstance(obj, float):
        return {"float": struct.pack(">d", obj).hex()}
    if isinstance(obj, str):
        return {"str": obj}
    if isinstance(obj, bytearray):
        return {"opaque": "builtins.bytearray"} if proto < 5 else {"bytes": bytes(obj).hex()}
    if isinstance(obj, bytes):
        # Before protocol 3, bytes are a call to _codecs.encode (or an empty bytes() call).
        if proto < 3:
            return {"opaque": "_codecs.encode" if obj else "builtins.bytes"}
        return {"bytes": obj.hex()}
    if isinstance(obj, tuple):
        return {"tuple": [canon(v, proto) for v in obj]}
    if isinstance(obj, list):
        return {"list": [canon(v, proto) for v in obj]}
    if isinstance(obj, collections.OrderedDict):
        return {"dict": [[canon(k, proto), canon(v, proto)] for k, v in obj.items()]}
    if isinstance(obj, dict):
        return {"dict": [[canon(k, proto), canon(v, proto)] for k, v in obj.items()]}
    if isinstance(obj, frozenset):
        return {"opaque": "builtins.frozenset"} if proto < 4 else {"frozenset": [canon(v, proto) for v in obj]}
    if isinstance(obj, set):
        return {"opaque": "builtins.set"} if proto < 4 else {"set": [canon(v, proto) for v in obj]}
    if isinstance(obj, datetime.date):
        return {"opaque": "datetime.date"}
    if isinstance(obj, fractions.Fraction):
        return {"opaque": "fractions.Fraction"}
    raise TypeError(type(obj))


def write_value_pickles():
    obj = value_object()
    expected = {}
    for proto in range(0, 6):
        data = pickle.dumps(obj, protocol=proto)
        (OUT / f"values_p{proto}.pkl").write_bytes(data)
        expected[f"values_p{proto}.pkl"] = canon(obj, proto)
    with open(OUT / "values.json", "w") as f:
        json.dump(expected, f, separators=(",", ":"), sort_keys=True)
        f.write("\n")


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    for p in OUT.iterdir():
        p.unlink()

    sd = plain_state_dict()
    torch.save(sd, OUT / "plain_default.pth")
    write_expected("plain_default", sd)
    for proto in (4, 5):
        torch.save(sd, OUT / f"plain_proto{proto}.pth", pickle_protocol=proto)
        write_expected(f"plain_proto{proto}", sd)
    # Protocol 1 (no PROTO opcode, text INT for bools, MARK-based tuples) still loads in torch.
    # Protocol 0 does not: its PERSID opcode takes a text line, so torch writes the repr of the
    # persistent-id tuple, which torch.load itself rejects. The reader's text opcodes are tested
    # with the plain pickles below instead.
    small = collections.OrderedDict(
        (k, sd[k]) for k in ("f32", "f16", "i64", "bool", "transposed", "shared_a", "shared_b", "scalar", "param")
    )
    small["text_only"] = "caf\u00e9 \\ \u20ac"
    small["flag"] = True
    torch.save(small, OUT / "plain_proto1.pth", pickle_protocol=1)
    write_expected("plain_proto1", small)

    write_value_pickles()

    msd = module_state_dict()
    torch.save(msd, OUT / "module_state_dict.pth")
    write_expected("module_state_dict", msd)

    torch.save(msd, OUT / "no_byteorder.pth", _disable_byteorder_record=True)
    write_expected("no_byteorder", msd)

    # torch.load byte-swaps a storage by its storage class, and _rebuild_tensor_v3 tensors
    # (uint16, ...) sit on an UntypedStorage (bytes), so torch itself never swaps those: leave
    # them out of the big-endian file rather than encode torch's behaviour either way.
    sd_big = collections.OrderedDict((k, v) for k, v in sd.items() if k != "u16")
    tmp = OUT / "_tmp_little.pth"
    torch.save(sd_big, tmp)
    byteswapped_copy(tmp, OUT / "big_endian.pth", "renamed_prefix")
    tmp.unlink()
    write_expected("big_endian", sd_big)

    ckpt, ckpt_sd = lightning_like_checkpoint()
    torch.save(ckpt, OUT / "lightning_like.ckpt")
    write_expected("lightning_like", ckpt_sd)

    trainer_sd = lightning_trainer_checkpoint(OUT / "lightning_trainer.ckpt")
    write_expected("lightning_trainer", trainer_sd)

    # Sanity: torch itself reads everything back to the expected values.
    for p in sorted(OUT.iterdir()):
        if p.suffix in (".pth", ".ckpt"):
            obj = torch.load(p, weights_only=False)
            got = obj["state_dict"] if "state_dict" in obj and isinstance(obj["state_dict"], dict) else obj
            with open(p.with_suffix(".json")) as f:
                exp = json.load(f)["tensors"]
            assert sorted(exp) == sorted(k for k, v in got.items() if isinstance(v, torch.Tensor)), p
            for k, e in exp.items():
                assert bits(got[k]) == e["bits"], (p, k)

    total = sum(p.stat().st_size for p in OUT.iterdir())
    print(f"wrote {len(list(OUT.iterdir()))} files, {total} bytes, into {OUT}", file=sys.stderr)


if __name__ == "__main__":
    main()
