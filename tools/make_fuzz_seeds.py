#!/usr/bin/env python3
"""Writes the fuzz targets' seed corpora (fuzz/corpus/<target>/seed-*) from the committed
fixtures: one small valid input per reader, so each fuzzer starts from the real formats.
Run from the repository root; the corpora are committed (cargo fuzz adds what it finds)."""

import io
import os
import struct
import zipfile
import zlib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORPUS = os.path.join(ROOT, "fuzz", "corpus")


def put(target, name, data):
    d = os.path.join(CORPUS, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "seed-" + name), "wb") as f:
        f.write(data)


def read(*parts):
    with open(os.path.join(ROOT, *parts), "rb") as f:
        return f.read()


def png(width, height, rgb):
    """A minimal RGB PNG, no filters."""
    def chunk(kind, body):
        return (struct.pack(">I", len(body)) + kind + body
                + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF))
    rows = b"".join(b"\x00" + bytes(rgb) * width for _ in range(height))
    return (b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


ckpt = ("checkpoint", "tests", "fixtures", "checkpoint")
for name in ["action_head--10_checkpoint.pt", "nested_state.pt", "proprio_projector--10_checkpoint.pt"]:
    data = read(*ckpt, name)
    put("torch_pt", name, data)
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        pkl = [n for n in z.namelist() if n.endswith("/data.pkl")][0]
        put("pickle", name + ".pkl", z.read(pkl))
put("safetensors", "single.safetensors", read(*ckpt, "single", "model.safetensors"))
put("safetensors", "shard1.safetensors", read(*ckpt, "sharded", "model-00001-of-00002.safetensors"))
put("shard_index", "index.json",
    b'{"metadata": {"total_size": 16}, "weight_map": {"a": "model-00001-of-00002.safetensors",'
    b' "b": "model-00002-of-00002.safetensors"}}')
for name in ["openvla-oft-demo.toml", "pi05-demo.toml"]:
    put("config_toml", name, read("configs", name))
for name in ["openvla-oft-mini.toml", "pi05-mini.toml"]:
    put("config_toml", name, read("configs", "bench", name))
oft = ("adapters", "openvla-oft", "tests", "fixtures", "tiny-oft")
put("model_config_json", "oft-config.json", b"\x00" + read(*oft, "config.json"))
put("model_config_json", "pi05-config.json",
    b"\x01" + read("adapters", "pi05", "tests", "fixtures", "tiny-pi05", "config.json"))
put("model_config_json", "dataset_statistics.json", b"\x02" + read(*oft, "dataset_statistics.json"))
put("image", "2x2.png", png(2, 2, (200, 30, 40)))
put("image", "small100x60.png", read("nn", "tests", "fixtures", "preprocess", "small100x60.png"))
put("observation", "obs.json", b'{"images": ["a.png", null], "state": [0.5, -1.0], "prompt": "pick up the cup"}')
def wire(tensors):
    """The plugin wire container: u64 LE header length, JSON header, data."""
    import json
    entries, data = [], b""
    for name, dtype, shape, raw in tensors:
        entries.append({"name": name, "dtype": dtype, "shape": shape, "offset": len(data), "len": len(raw)})
        data += raw
    header = json.dumps(entries, separators=(",", ":")).encode()
    return struct.pack("<Q", len(header)) + header + data


put("plugin_wire", "noise.bin", wire([("noise", "F32", [1, 2, 2], struct.pack("<4f", 0.5, -1.0, 2.0, 0.0))]))
put("plugin_wire", "two-tensors.bin", wire([
    ("layer0.mlp.energy", "F32", [3], struct.pack("<3f", 1.0, 2.0, 3.0)),
    ("layer0.mlp.kept", "I64", [2], struct.pack("<2q", 0, 2)),
]))
put("episode_folder", "episode.json",
    b'{"prompt": "put the bowl on the plate", "cameras": ["third_person"]}\x00[1, 2]\n[3, 4]\n')
put("model_config_json", "cogact-config.json",
    b"\x03" + read("adapters", "cogact", "tests", "fixtures", "tiny-cogact", "config.json"))
put("config_toml", "cogact-demo.toml", read("configs", "cogact-demo.toml"))


def msgpack(v):
    """The msgpack subset openpi's client sends (str-keyed maps, bin, str, arrays, ints,
    floats, bools), written out so this script needs nothing from PyPI."""
    if isinstance(v, bool):
        return b"\xc3" if v else b"\xc2"
    if isinstance(v, int):
        return bytes([v]) if 0 <= v < 128 else b"\xd3" + struct.pack(">q", v)
    if isinstance(v, float):
        return b"\xcb" + struct.pack(">d", v)
    if isinstance(v, bytes):
        return b"\xc6" + struct.pack(">I", len(v)) + v
    if isinstance(v, str):
        b = v.encode()
        return b"\xdb" + struct.pack(">I", len(b)) + b
    if isinstance(v, (list, tuple)):
        return b"\xdd" + struct.pack(">I", len(v)) + b"".join(msgpack(x) for x in v)
    if isinstance(v, dict):
        return b"\xdf" + struct.pack(">I", len(v)) + b"".join(msgpack(k) + msgpack(x) for k, x in v.items())
    raise TypeError(v)


def ndarray(dtype, shape, raw):
    """openpi's msgpack_numpy encoding: bin keys."""
    return {b"__ndarray__": True, b"data": raw, b"dtype": dtype, b"shape": list(shape)}




img = ndarray("|u1", (4, 4, 3), bytes(range(48)))
put("serve_request", "libero.msgpack", msgpack({
    "observation/image": img, "observation/wrist_image": img,
    "observation/state": ndarray("<f8", (8,), struct.pack("<8d", *range(8))),
    "prompt": "pick up the bowl"}))
put("serve_request", "aloha.msgpack", msgpack({
    "images": {"cam_high": ndarray("|u1", (3, 2, 2), bytes(12))},
    "state": ndarray("<f4", (14,), struct.pack("<14f", *([0.5] * 14)))}))
