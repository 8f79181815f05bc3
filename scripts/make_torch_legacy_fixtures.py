#!/usr/bin/env python3
"""Generate the legacy-format (torch < 1.6, non-zip) test files for the Rust torch checkpoint
reader (src/io/torch/legacy.rs).

Run with the reference environment (torch 2.15):

    $REFENV/bin/python scripts/make_torch_legacy_fixtures.py

Writes into fixtures/weights/torch_legacy/:
  * files written by torch.save(..., _use_new_zipfile_serialization=False):
      plain.pth               a plain state dict: f32, f64, f16, bf16, int64, int32, uint8, bool,
                              a transposed and a strided view, a broadcast (stride 0) view, 0-dim
                              and empty tensors, two tensors on one storage at different offsets,
                              parameters, and non-tensor entries;
      plain_proto4.pth        part of it with pickle protocol 4 (frames, MEMOIZE);
      state_dict_extra.pth    {'epoch', 'state_dict', 'optimizer', 'arch'} (kornia / HardNet style);
      model_state_dict.pth.tar {'n_iter': 3, 'model_state_dict', 'optimizer_state_dict', 'loss'}
                              (pytorch-superpoint style);
      batchnorm.pth           a Conv2d + BatchNorm2d module's state dict (num_batches_tracked);
      whole_module.pth        a pickled nn.Module (not a state dict: the reader must refuse it);
  * files in the same layout written by this script, the way torch < 0.4 under Python 2 wrote
    them (torch 2.15 cannot write these any more, but reads them):
      old_style.pth           {'epoch', 'state_dict'} with the state dict as OrderedDict(items),
                              tensors rebuilt by the 4-argument torch._utils._rebuild_tensor and
                              storages located on 'cuda:0' (the layout of kornia's AffNet.pth);
      storage_views.pth       tensors on storage views (non-None view_metadata);
  * <file>.json               what the reader must return, taken from torch.load of the written
                              file: every state-dict tensor with its shape, dtype and values as
                              hex bit patterns of the f64 widening (the format of
                              make_torch_io_fixtures.py); whole_module.json names the error.

Every file is read back with torch.load and compared with the tensors that were saved. The
output is reproducible byte for byte: torch names storages by memory address, so the keys of
the torch.save files are renamed afterwards (same length, same order), and the module source
torch stores with a whole module is replaced by a fixed stand-in. Corrupt and truncated variants
are made by the Rust test itself.
"""

import collections
import io
import json
import pickle
import struct
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fixtures" / "weights" / "torch_legacy"

MAGIC_NUMBER = 0x1950A86A20F9469CFC6C
PROTOCOL_VERSION = 1001


def bits(t: torch.Tensor):
    flat = t.detach().to(torch.float64).contiguous().reshape(-1).tolist()
    return [struct.pack(">d", v).hex() for v in flat]


def expected_for(state_dict):
    return {
        "tensors": {
            k: {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", ""), "bits": bits(v)}
            for k, v in state_dict.items()
            if isinstance(v, torch.Tensor)
        }
    }


def select_state_dict(obj):
    """The reader's rule: the first of 'state_dict', 'model_state_dict' holding a dict, else the object."""
    for name in ("state_dict", "model_state_dict"):
        if isinstance(obj.get(name), dict):
            return obj[name]
    return obj


def write_checked(name, saved_state_dict):
    """Loads `name` with torch, checks it against the saved state dict and writes <name>.json."""
    path = OUT / name
    with open(path, "rb") as f:
        assert not f.read(4).startswith(b"PK"), f"{name} is a zip file"
    loaded = select_state_dict(torch.load(path, map_location="cpu", weights_only=False))
    assert list(loaded) == list(saved_state_dict), (name, list(loaded))
    for k, v in saved_state_dict.items():
        if isinstance(v, torch.Tensor):
            assert loaded[k].dtype == v.dtype and loaded[k].shape == v.shape, (name, k)
            assert bits(loaded[k]) == bits(v), (name, k)
    with open(OUT / f"{name}.json", "w") as f:
        json.dump(expected_for(loaded), f, indent=1, sort_keys=True)
        f.write("\n")


def legacy_save(obj, name, pickle_protocol=2):
    torch.save(obj, OUT / name, _use_new_zipfile_serialization=False, pickle_protocol=pickle_protocol)
    canonical_keys(OUT / name, pickle_protocol)


ELEMENT_SIZE = {"DoubleStorage": 8, "FloatStorage": 4, "HalfStorage": 2, "BFloat16Storage": 2, "LongStorage": 8,
                "IntStorage": 4, "ShortStorage": 2, "CharStorage": 1, "ByteStorage": 1, "BoolStorage": 1}


def canonical_keys(path, protocol):
    """Renames the storage keys of a legacy file (decimal memory addresses) to zero-padded
    counters of the same length in order of first use, and writes the key list and the storage
    records in that order, so that the file no longer depends on where torch allocated."""
    data = path.read_bytes()
    f = io.BytesIO(data)
    for _ in range(3):
        pickle.load(f)
    first_use = {}  # old key -> storage class name, in order of first use

    class Inert:
        def __init__(self, *a, **k):
            pass

        def __setstate__(self, state):
            pass

    class Probe(pickle.Unpickler):
        def find_class(self, module, name):
            if name.endswith("Storage"):
                return name
            if (module, name) == ("collections", "OrderedDict"):
                return collections.OrderedDict
            return Inert

        def persistent_load(self, pid):
            if pid[0] == "storage":
                first_use.setdefault(pid[2], pid[1])
                return None
            return Inert

    start = f.tell()
    Probe(f).load()
    object_end = f.tell()
    keys = pickle.load(f)
    assert keys == sorted(keys) and sorted(keys) == sorted(first_use), (keys, first_use)
    width = len(keys[0])
    assert all(len(k) == width for k in keys), f"storage keys of different lengths, rerun: {keys}"
    records, pos = {}, f.tell()
    for key in keys:
        numel = struct.unpack("<q", data[pos:pos + 8])[0]
        end = pos + 8 + numel * ELEMENT_SIZE[first_use[key]]
        records[key] = data[pos:end]
        pos = end
    assert pos == len(data)
    rename = {old: f"{i:0{width}d}" for i, old in enumerate(first_use)}
    body = data[start:object_end]
    # Same-length replacement inside the length-prefixed string opcodes (BINUNICODE for
    # protocol 2, SHORT_BINUNICODE for 4), so frame lengths and everything else stay valid.
    for old, new in rename.items():
        count = 0
        for opcode in (b"X" + struct.pack("<I", width), b"\x8c" + bytes([width])):
            count += body.count(opcode + old.encode())
            body = body.replace(opcode + old.encode(), opcode + new.encode())
        assert count >= 1, (path, old)
    order = sorted(first_use, key=lambda k: rename[k])
    out = data[:start] + body + pickle.dumps([rename[k] for k in order], protocol=protocol)
    path.write_bytes(out + b"".join(records[k] for k in order))


def plain_state_dict():
    g = torch.Generator().manual_seed(4321)
    sd = collections.OrderedDict()
    sd["f32"] = torch.randn(3, 4, generator=g)
    sd["f64"] = torch.randn(2, 3, generator=g, dtype=torch.float64)
    sd["f16"] = torch.tensor([0.0, -0.0, 1.0, -2.5, 65504.0, 6.0e-8, float("inf"), float("nan")], dtype=torch.float16)
    sd["bf16"] = torch.tensor([1.0, -3.140625, 1.0e-40, float("-inf")], dtype=torch.bfloat16)
    sd["i64"] = torch.tensor([0, -1, 2**40 + 7, -(2**53), -(2**63)], dtype=torch.int64)
    sd["i32"] = torch.tensor([[-(2**31), 2**31 - 1], [5, -6]], dtype=torch.int32)
    sd["u8"] = torch.tensor([0, 255, 17], dtype=torch.uint8)
    sd["bool"] = torch.tensor([True, False, True])
    sd["transposed"] = torch.randn(3, 4, generator=g).t()
    sd["strided"] = torch.randn(4, 6, generator=g)[1:, ::2]
    shared = torch.randn(12, generator=g)
    sd["shared_a"] = shared[2:5]
    sd["shared_b"] = shared[5:11].view(2, 3)
    sd["expanded"] = torch.randn(3, generator=g).expand(2, 3)
    sd["scalar"] = torch.tensor(-1.25)
    sd["scalar_i64"] = torch.tensor(7)
    sd["empty"] = torch.zeros(0, 3)
    sd["param"] = torch.nn.Parameter(torch.randn(2, 2, generator=g))
    sd["nested"] = {"inner": torch.ones(2)}
    sd["an_int"] = 5
    sd["a_list"] = [torch.ones(1), 2.5, None]
    return sd


def small_module():
    torch.manual_seed(3)
    return torch.nn.Sequential(torch.nn.Conv2d(1, 2, 3), torch.nn.ReLU(), torch.nn.Conv2d(2, 3, 1))


def optimizer_state(model):
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss = model(torch.randn(2, 1, 5, 5)).pow(2).mean()
    loss.backward()
    opt.step()
    return opt.state_dict()


def batchnorm_state_dict():
    torch.manual_seed(9)
    m = torch.nn.Sequential(torch.nn.Conv2d(1, 3, 3), torch.nn.BatchNorm2d(3), torch.nn.ReLU())
    m.train()
    for _ in range(3):
        m(torch.randn(4, 1, 6, 6))  # running stats, num_batches_tracked = 3
    return m.state_dict()


# ----- the old (torch < 0.4, Python 2) writer, by hand -----


class StorageRef:
    """A storage to pickle as a persistent id: the whole storage of `tensor`, or the view
    `(view_key, offset, numel)` of it."""

    def __init__(self, tensor, view=None):
        self.tensor = tensor
        self.view = view


STORAGE_CLASS = {torch.float32: torch.FloatStorage, torch.float64: torch.DoubleStorage, torch.int64: torch.LongStorage}


class Keys:
    """Storage keys for the hand-written files: address-like decimal strings, as torch wrote,
    but deterministic."""

    def __init__(self):
        self.by_cdata = {}

    def __call__(self, t):
        return self.by_cdata.setdefault(t.untyped_storage()._cdata, str(94283412167392 + 4096 * len(self.by_cdata)))


def old_style_save(obj, path, keys, location="cuda:0", rebuild_on=None):
    """Writes `obj` in the legacy layout with the conventions of torch < 0.4 under Python 2:
    OrderedDicts as OrderedDict([[key, value], ...]) calls, tensors as
    torch._utils._rebuild_tensor(storage, offset, size, stride). `rebuild_on` maps id(tensor) to
    (StorageRef, offset) for tensors to rebuild on a storage view."""
    rebuild_on = rebuild_on or {}
    roots = {}

    class Pickler(pickle.Pickler):
        def persistent_id(self, o):
            if not isinstance(o, StorageRef):
                return None
            t = o.tensor
            key = keys(t)
            numel = t.untyped_storage().nbytes() // t.element_size()
            roots.setdefault(key, t)
            return ("storage", STORAGE_CLASS[t.dtype], key, location, numel, o.view)

        def reducer_override(self, o):
            if isinstance(o, collections.OrderedDict):
                return collections.OrderedDict, ([[k, v] for k, v in o.items()],)
            if isinstance(o, torch.Tensor):
                ref, offset = rebuild_on.get(id(o), (StorageRef(o), o.storage_offset()))
                return torch._utils._rebuild_tensor, (ref, offset, tuple(o.size()), o.stride())
            return NotImplemented

    sys_info = {"protocol_version": PROTOCOL_VERSION, "little_endian": True,
                "type_sizes": {"short": 2, "int": 4, "long": 8}}
    f = io.BytesIO()
    for header in (MAGIC_NUMBER, PROTOCOL_VERSION, sys_info):
        pickle.dump(header, f, protocol=2)
    Pickler(f, protocol=2).dump(obj)
    listed = sorted(roots)
    pickle.dump(listed, f, protocol=2)
    for key in listed:
        t = roots[key]
        flat = torch.empty(0, dtype=t.dtype).set_(t.untyped_storage())
        f.write(struct.pack("<q", flat.numel()))
        f.write(flat.numpy().tobytes())  # the host (x86) is little-endian, as the format is
    path.write_bytes(f.getvalue())


def old_style_state_dict():
    torch.manual_seed(21)
    m = torch.nn.Sequential(torch.nn.Conv2d(1, 2, 3, bias=False), torch.nn.BatchNorm2d(2, affine=False))
    sd = m.state_dict()
    # torch < 0.4 had no num_batches_tracked.
    return collections.OrderedDict((k, v.clone()) for k, v in sd.items() if not k.endswith("num_batches_tracked"))


def storage_views_fixture(path):
    """Tensors on two views of one root storage, and one on the root itself."""
    root = torch.arange(20, dtype=torch.float32) * 0.5 - 3.0
    keys = Keys()
    key = keys(root)
    view_a = StorageRef(root, (key + "_a", 4, 10))
    view_b = StorageRef(root, (key + "_b", 10, 10))
    # What each tensor is, as elements of the root: a = view_a[2:8] as 2x3, b = view_b[0:8:2],
    # c = root[1:19:3] transposed, d = view_a[9] (0-dim).
    a = root[6:12].view(2, 3)
    b = root[10:18:2]
    c = root[1:19:3].view(2, 3).t()
    d = root[13]
    rebuild_on = {id(a): (view_a, 2), id(b): (view_b, 0), id(d): (view_a, 9)}
    sd = collections.OrderedDict([("a", a), ("b", b), ("c", c), ("d", d)])
    old_style_save(sd, path, keys, location="cpu", rebuild_on=rebuild_on)
    return sd


def main():
    OUT.mkdir(parents=True, exist_ok=True)
    for p in OUT.iterdir():
        p.unlink()

    sd = plain_state_dict()
    legacy_save(sd, "plain.pth")
    write_checked("plain.pth", sd)

    small = collections.OrderedDict((k, sd[k]) for k in ("f32", "f16", "i64", "transposed", "shared_a", "shared_b", "scalar"))
    legacy_save(small, "plain_proto4.pth", pickle_protocol=4)
    write_checked("plain_proto4.pth", small)

    m = small_module()
    msd = m.state_dict()
    legacy_save({"epoch": 20, "state_dict": msd, "optimizer": optimizer_state(m), "arch": "tiny"}, "state_dict_extra.pth")
    write_checked("state_dict_extra.pth", msd)

    m = small_module()
    msd = m.state_dict()
    ckpt = {"n_iter": 3, "model_state_dict": msd, "optimizer_state_dict": optimizer_state(m), "loss": 0.5}
    legacy_save(ckpt, "model_state_dict.pth.tar")
    write_checked("model_state_dict.pth.tar", msd)

    bsd = batchnorm_state_dict()
    assert int(bsd["1.num_batches_tracked"]) == 3
    legacy_save(bsd, "batchnorm.pth")
    write_checked("batchnorm.pth", bsd)

    # torch stores the class's source file and text with a whole module: a fixed stand-in keeps
    # machine paths out of the fixture (torch.load only warns that the source differs).
    real_source = torch.serialization.get_source_lines_and_file
    torch.serialization.get_source_lines_and_file = lambda obj: (["class Linear: pass\n"], 0, "linear.py")
    try:
        torch.manual_seed(1)
        legacy_save(torch.nn.Linear(2, 1), "whole_module.pth")
    finally:
        torch.serialization.get_source_lines_and_file = real_source
    with open(OUT / "whole_module.pth.json", "w") as f:
        json.dump({"error": "a whole pickled object such as an nn.Module cannot be read"}, f, indent=1)
        f.write("\n")

    osd = old_style_state_dict()
    old_style_save({"epoch": 20, "state_dict": osd}, OUT / "old_style.pth", Keys())
    write_checked("old_style.pth", osd)

    vsd = storage_views_fixture(OUT / "storage_views.pth")
    write_checked("storage_views.pth", vsd)

    total = sum(p.stat().st_size for p in OUT.iterdir())
    print(f"wrote {len(list(OUT.iterdir()))} files, {total} bytes, into {OUT}", file=sys.stderr)


if __name__ == "__main__":
    main()
