"""Damaged and unusual input files given to the artiseg command line.

The promise under test (README, "Command line"): bad input gets one line ``artiseg: error: ...`` on stderr, exit
code 2 and no traceback; a file that loads cleanly gives exit 0; and nothing is left behind (no ``.NAME.*.part`` /
``.NAME.*.probe`` file, no hidden staging folder, no output on failure). Arrays in big-endian byte order hold valid
data, so they must load (exit 0).

Only the command line and the public API are used: every case goes through ``artiseg.cli.main`` (the documented
entry point, the one the ``artiseg`` console script calls), and one case is also run through the real console
script to check that the in-process driver reports what a shell would see.

Run alone with ``pytest tests/test_damaged_files.py`` (about a minute on 2 cores); it is marked slow.

Each CLI start imports torch (2-4 s), so the module doubles as its own driver: the fixture runs
``python test_damaged_files.py --driver WORKDIR`` once. That process builds small valid inputs with the CLI
(``synth arm --grid 16 --frames 5``, ``synth ... --cameras 2``, ``fit``, ``carve``; the silhouette folders and the
TOML config are written from those), makes every mutant with a fixed seed, runs every case in-process with
``artiseg.cli.main`` (stdout and stderr captured at the file-descriptor level, a per-case time limit), and writes
``WORKDIR/results.json``; each parametrised test then checks one case.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import random
import shutil
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

SEED = 20240601
GRID, FRAMES, CAMERAS, IMAGE = 20, 5, 2, 16  # 20^3: the hand keeps voxels (at 16^3 it has 4)
CASE_LIMIT_S = 30.0  # a damaged file must never make a command run for long; --smooth 1e9 gets 3 s (a plain export takes under 1 s)
QUICK_FIT = ["--quiet", "--set", "em.iterations=1", "--set", "init.method=staged", "--set", "pose.final_iterations=1"]

# ----------------------------------------------------------------------------------------------------------------
# The cases (a static list, so that pytest can parametrise before anything is built)
# ----------------------------------------------------------------------------------------------------------------

# zip-container mutations, applied to every .npz kind; "expect": ok (must exit 0), error (must exit 2), either
NPZ_MUTATIONS = {
    "valid": "ok",  # the file as the CLI wrote it (control)
    "native": "ok",  # rewritten with np.savez_compressed, native byte order (control of "bigendian")
    "bigendian": "ok",  # the same arrays as '>f4'/'>f8'/'>i8'/'>u2'/'>U' (valid data: byte order must not matter)
    **{f"flip{i}": "either" for i in range(4)},  # 3 random bytes XOR-ed anywhere in the file
    **{f"flipcd{i}": "either" for i in range(2)},  # 3 random bytes XOR-ed in the central directory / end record
    **{f"trunc{i}": "either" for i in range(4)},  # cut at a random point
    "empty": "error",  # 0 bytes
    "encrypted": "either",  # flag bit 0x1 set in every local and central header
    "method99": "either",  # compression method 99 (AES) in every local and central header
    "nonutf8": "either",  # the main member's name gets a 0xff byte, with the UTF-8 flag 0x800 set
    "cp437name": "either",  # the same byte without the UTF-8 flag (a legal cp437 name: the key is then missing)
    **{f"deflate{i}": "either" for i in range(3)},  # np.savez_compressed, then bytes flipped in a member's data
    **{f"npyheader{i}": "either" for i in range(4)},  # 3 random bytes of the main member's .npy header replaced
    "npyheader_brace": "either",  # the header dict's closing '}' blanked (tokenize.TokenError in numpy)
}
VOLUME_EXTRA = {"bigendian_f4": "ok", "native_f4": "ok"}  # volumes as float 0/1 (a distance-like float input)
BOOL_SPACING = {"spacing_bool": "error"}  # spacing [True, True, True]: not a voxel size
REFINE_MUTATIONS = [
    "valid",
    "bigendian",
    "trunc0",
    "flip0",
    "encrypted",
    "method99",
    "nonutf8",
    "deflate0",
    "npyheader_brace",
]  # export --refine is costly (2-3 s a clean run): the structural cases only

# one array at a time in big-endian order, to find every place that reads it (cheap consumers only)
PER_KEY_BIGENDIAN = {
    "fit_volumes": ["volumes", "spacing", "origin"],
    "eval_truth": ["volumes", "gt_labels", "gt_poses", "spacing", "origin"],
    "carve_silnpz": ["masks", "K", "Rt", "bounds", "resolution"],
    "eval_result": [
        "labels",
        "posterior",
        "poses",
        "spacing",
        "origin",
        "frame_loglik",
        "sigma",
        "iterations",
        "alpha",
        "beta",
        "format_version",
        "timings_json",
        "history_json",
        "config_json",
    ],
}

NPY_MUTATIONS = {
    "valid": "ok",
    "bigendian": "ok",  # volumes '>i8' 0/1
    "native": "ok",
    "bigendian_f4": "ok",
    "native_f4": "ok",
    **{f"flip{i}": "either" for i in range(3)},
    **{f"trunc{i}": "either" for i in range(3)},
    "empty": "error",
    **{f"npyheader{i}": "either" for i in range(3)},
    "npyheader_brace": "either",
}

FOLDER_PNG_MUTATIONS = {
    "valid": "ok",
    **{f"json_flip{i}": "either" for i in range(3)},
    **{f"json_trunc{i}": "either" for i in range(3)},
    "json_random": "error",
    "json_nonutf8": "error",  # a 0xff byte inside a camera name
    "json_bool_bounds": "error",  # bounds [[false x3], [true x3]]: booleans are not a box
    **{f"img_flip{i}": "either" for i in range(4)},
    **{f"img_trunc{i}": "either" for i in range(3)},
    "img_random": "error",
    "img_empty": "error",
}
FOLDER_OTHER_MUTATIONS = {"valid": "ok", **{f"img_flip{i}": "either" for i in range(6)},
                          **{f"img_trunc{i}": "either" for i in range(2)}}  # fmt: skip
FOLDER_KINDS = {  # kind: (file suffix, PIL image of a 0/1 mask)
    "folder_png": ".png", "folder_bmp": ".bmp", "folder_tif": ".tif", "folder_pgm": ".pgm",
    "folder_tif16be": ".tif", "folder_tif16le": ".tif", "folder_pgm16": ".pgm",
}  # fmt: skip

TOML_MUTATIONS = {
    "valid": "ok",
    **{f"flip{i}": "either" for i in range(3)},
    **{f"trunc{i}": "either" for i in range(3)},
    **{f"random{i}": "error" for i in range(3)},  # 200 random bytes
    "nonutf8": "error",  # a 0xff byte in a comment: TOML is UTF-8
    "utf16": "error",  # the valid text saved as UTF-16 (with BOM)
    "bool_option": "error",  # em.iterations = true
}

# consumer: (file kind, argv template, which mutations). {in}: the mutant; {out}: the case's own output folder;
# {base}: the valid inputs.
CONSUMERS = {
    "fit_volumes": ("scene", ["fit", "{in}", "--parts", "1", "--out", "{out}/r.npz", *QUICK_FIT]),
    "eval_truth": ("scene", ["eval", "{base}/res.npz", "{in}"]),
    "refine_volumes": ("scene", ["export", "{base}/res.npz", "--out", "{out}/exp", "--refine", "{in}"]),
    "carve_silnpz": ("silnpz", ["carve", "{in}", "--out", "{out}/h.npz", "--quiet"]),
    "fit_silnpz": ("silnpz", ["fit", "{in}", "--parts", "1", "--out", "{out}/r.npz", *QUICK_FIT]),
    "refine_silnpz": ("silnpz", ["export", "{base}/res.npz", "--out", "{out}/exp", "--refine", "{in}"]),
    "eval_result": ("result", ["eval", "{in}", "{base}/scene.npz"]),
    "export_result": ("result", ["export", "{in}", "--out", "{out}/exp"]),
    "fit_start": (
        "result",
        ["fit", "{base}/scene.npz", "--parts", "3", "--start", "{in}", "--out", "{out}/r.npz", *QUICK_FIT],
    ),  # fmt: skip
    "fit_hulls": ("hulls", ["fit", "{in}", "--hulls", "--parts", "1", "--out", "{out}/r.npz", *QUICK_FIT]),
    "fit_npy": ("npy", ["fit", "{in}", "--parts", "1", "--out", "{out}/r.npz", *QUICK_FIT]),
    **{f"carve_{k}": (k, ["carve", "{in}", "--out", "{out}/h.npz", "--quiet"]) for k in FOLDER_KINDS},
    "fit_folder_png": ("folder_png", ["fit", "{in}", "--parts", "1", "--out", "{out}/r.npz", *QUICK_FIT]),
    "demo_config": (
        "toml",
        ["demo", "--out", "{out}/demo", "--frames", str(FRAMES), "--grid", str(GRID), "--quiet", "--config", "{in}"],
    ),  # fmt: skip
    "fit_config": (
        "toml",
        ["fit", "{base}/scene.npz", "--parts", "1", "--out", "{out}/r.npz", "--quiet", "--config", "{in}"],
    ),  # fmt: skip
}


@dataclasses.dataclass(frozen=True)
class Case:
    consumer: str
    kind: str
    mutation: str
    expect: str  # ok, error or either
    argv: tuple[str, ...]
    limit_s: float = CASE_LIMIT_S

    @property
    def id(self) -> str:
        return f"{self.consumer}-{self.mutation}"


def _mutations(consumer: str, kind: str) -> dict[str, str]:
    if kind in ("scene", "silnpz", "result", "hulls"):
        muts = dict(NPZ_MUTATIONS)
        if kind in ("scene", "hulls"):
            muts.update(VOLUME_EXTRA)
        if kind in ("scene", "result", "hulls"):
            muts.update(BOOL_SPACING)
        muts.update({f"be_{key}": "ok" for key in PER_KEY_BIGENDIAN.get(consumer, [])})
        if consumer.startswith("refine_"):
            muts = {m: muts[m] for m in REFINE_MUTATIONS if not (m == "valid" and kind == "silnpz")}
        if kind == "hulls":  # the same container as a scene: byte order and spacing only
            muts = {m: muts[m] for m in ("valid", "native", "bigendian", "native_f4", "bigendian_f4", "spacing_bool")}
        return muts
    if kind == "npy":
        return dict(NPY_MUTATIONS)
    if kind == "folder_png":
        if consumer.startswith("fit_"):
            return {m: FOLDER_PNG_MUTATIONS[m] for m in ("valid", "json_random", "img_trunc0", "img_random")}
        return dict(FOLDER_PNG_MUTATIONS)
    if kind in ("folder_tif16be", "folder_tif16le", "folder_pgm16"):
        return {"valid": "ok"}  # 16-bit masks, 0/65535: big-endian (MM TIFF, PGM) and little-endian (II TIFF)
    if kind.startswith("folder_"):
        return dict(FOLDER_OTHER_MUTATIONS)
    if kind == "toml":
        if consumer == "demo_config":  # the same loader as fit's; a clean demo run is costly, so refusals only
            return {m: TOML_MUTATIONS[m] for m in ("random0", "nonutf8", "utf16", "bool_option")}
        return dict(TOML_MUTATIONS)
    raise AssertionError(kind)


def build_cases() -> list[Case]:
    cases = []
    for consumer, (kind, argv) in CONSUMERS.items():
        for mutation, expect in _mutations(consumer, kind).items():
            cases.append(Case(consumer, kind, mutation, expect, tuple(argv)))
    # two argument checks the external harness reported next to the files (cheap: no file damage involved)
    cases.append(Case("synth", "args", "cameras0", "error",
                      ("synth", "arm", "--grid", str(GRID), "--frames", str(FRAMES), "--cameras", "0", "--out",
                       "{out}/s.npz")))  # fmt: skip
    cases.append(
        Case(
            "export",
            "args",
            "smooth_1e9",
            "error",
            ("export", "{base}/res.npz", "--out", "{out}/exp", "--smooth", "1000000000"),
            limit_s=3.0,
        )
    )
    return cases


CASES = build_cases()
ENTRY_POINT_CASE = "fit_config-random0"  # rerun through the real console script

# ----------------------------------------------------------------------------------------------------------------
# Mutations (pure bytes / numpy / zipfile / PIL: no artiseg)
# ----------------------------------------------------------------------------------------------------------------


def _rng(kind: str, mutation: str) -> random.Random:
    return random.Random(f"{SEED}:{kind}:{mutation}")


def flip_bytes(data: bytes, rng: random.Random, count: int = 3, lo: int = 0, hi: int | None = None) -> bytes:
    b = bytearray(data)
    hi = len(b) if hi is None else hi
    for pos in rng.sample(range(lo, hi), min(count, hi - lo)):
        b[pos] ^= rng.randrange(1, 256)
    return bytes(b)


def zip_members(data: bytes) -> list[dict[str, int | bytes]]:
    """Every member of a (small, non-zip64-directory) zip: offsets of its central and local headers, name, data."""
    eocd = data.rfind(b"PK\x05\x06")
    count = struct.unpack_from("<H", data, eocd + 10)[0]
    p = struct.unpack_from("<I", data, eocd + 16)[0]
    out = []
    for _ in range(count):
        assert data[p : p + 4] == b"PK\x01\x02"
        csize = struct.unpack_from("<I", data, p + 20)[0]
        nlen, xlen, clen = struct.unpack_from("<HHH", data, p + 28)
        local = struct.unpack_from("<I", data, p + 42)[0]
        lnlen, lxlen = struct.unpack_from("<HH", data, local + 26)
        out.append({"central": p, "local": local, "name": data[p + 46 : p + 46 + nlen], "csize": csize,
                    "data": local + 30 + lnlen + lxlen})  # fmt: skip
        p += 46 + nlen + xlen + clen
    return out


def central_dir_start(data: bytes) -> int:
    eocd = data.rfind(b"PK\x05\x06")
    return struct.unpack_from("<I", data, eocd + 16)[0]


def _set16(b: bytearray, at: int, value: int) -> None:
    struct.pack_into("<H", b, at, value)


def zip_flag(data: bytes, bit: int) -> bytes:
    b = bytearray(data)
    for m in zip_members(data):
        _set16(b, m["central"] + 8, struct.unpack_from("<H", b, m["central"] + 8)[0] | bit)
        _set16(b, m["local"] + 6, struct.unpack_from("<H", b, m["local"] + 6)[0] | bit)
    return bytes(b)


def zip_method(data: bytes, method: int) -> bytes:
    b = bytearray(data)
    for m in zip_members(data):
        _set16(b, m["central"] + 10, method)
        _set16(b, m["local"] + 8, method)
    return bytes(b)


def zip_rename_byte(data: bytes, member: str, utf8_flag: bool) -> bytes:
    """The first byte of ``member``'s name replaced by 0xff in both headers (same length: offsets hold)."""
    b = bytearray(data)
    for m in zip_members(data):
        if m["name"] == member.encode():
            b[m["central"] + 46] = 0xFF
            b[m["local"] + 30] = 0xFF
            if utf8_flag:
                _set16(b, m["central"] + 8, struct.unpack_from("<H", b, m["central"] + 8)[0] | 0x800)
                _set16(b, m["local"] + 6, struct.unpack_from("<H", b, m["local"] + 6)[0] | 0x800)
            return bytes(b)
    raise AssertionError(f"no member {member}")


def npz_bytes(arrays: dict[str, np.ndarray], compressed: bool = True) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array, allow_pickle=False)
    return buf.getvalue()


def damage_npy_header(raw: bytes, rng: random.Random | None) -> bytes:
    """Replace 3 random bytes of an .npy header's dict text (or blank its closing brace when ``rng`` is None)."""
    major = raw[6]
    start = 10 if major == 1 else 12
    hlen = struct.unpack_from("<H" if major == 1 else "<I", raw, 8)[0]
    text_end = raw.index(b"}", start, start + hlen) + 1
    b = bytearray(raw)
    if rng is None:
        b[text_end - 1] = ord(" ")
    else:
        for pos in rng.sample(range(start, text_end), 3):
            b[pos] = rng.randrange(256)
    return bytes(b)


def canonical_npz(path: Path, kind: str) -> bytes:
    """The arrays of ``path`` in a byte-for-byte reproducible .npz (fixed member dates; a result's timings, the one
    thing that changes from fit to fit, zeroed), so that a seeded byte flip hits the same byte in every session."""
    arrays = dict(np.load(path, allow_pickle=False))
    if kind == "result":
        arrays["timings_json"] = np.asarray(json.dumps({k: 0.0 for k in json.loads(str(arrays["timings_json"]))}))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for key, a in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(info, npy_bytes(a))
    return buf.getvalue()


def zip_of(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name, raw in members.items():
            z.writestr(name, raw)
    return buf.getvalue()


def swap_order(arrays: dict[str, np.ndarray], order: str, kind: str, float_volumes: bool = False) -> dict:
    """Every array with byte order ``order`` ('>' or '<'): same values, same kind and size. Occupancy (bool) volumes
    become 0/1 '>i8' (or '>f4' with ``float_volumes``) and masks 0/65535 '>u2', so that they have a byte order."""
    out = {}
    for key, a in arrays.items():
        if key == "volumes" and a.dtype == bool:
            a = a.astype(np.float32 if float_volumes else np.int64)
        elif key == "masks" and a.dtype == bool:
            a = a.astype(np.uint16) * np.uint16(65535)
        if a.dtype.kind in "iufcU" and a.dtype.itemsize > 1:
            a = a.astype(a.dtype.newbyteorder(order))
        out[key] = a
    return out


# mutations that change the data on purpose (valid data in another form): no comparison with the original
TRANSFORMS = (
    "valid",
    "native",
    "bigendian",
    "native_f4",
    "bigendian_f4",
    "spacing_bool",
    "json_bool_bounds",
    "bool_option",
    "be_",
)
MAIN_MEMBER = {"scene": "volumes", "hulls": "volumes", "silnpz": "masks", "result": "posterior"}
# integrity-protected damage: a zip's CRC-32 covers every data byte, so a changed value must never load
CRC_PROTECTED = ("flip", "flipcd", "trunc", "deflate", "encrypted", "method99")


def mutate_npz(kind: str, base: Path, mutation: str, dest: Path) -> None:
    """``valid`` is the file as the CLI wrote it; the byte-level damage starts from its canonical copy."""
    data = base.read_bytes() if mutation == "valid" else canonical_npz(base, kind)
    arrays = dict(np.load(io.BytesIO(data), allow_pickle=False))
    rng = _rng(kind, mutation)
    main = MAIN_MEMBER[kind]
    if mutation == "valid":
        out = data
    elif mutation == "native":
        out = npz_bytes(swap_order(arrays, "<", kind))
    elif mutation == "bigendian":
        out = npz_bytes(swap_order(arrays, ">", kind))
    elif mutation == "native_f4":
        out = npz_bytes(swap_order(arrays, "<", kind, float_volumes=True))
    elif mutation == "bigendian_f4":
        out = npz_bytes(swap_order(arrays, ">", kind, float_volumes=True))
    elif mutation.startswith("be_"):
        key = mutation[3:]
        out = npz_bytes({**arrays, key: swap_order({key: arrays[key]}, ">", kind)[key]})
    elif mutation == "spacing_bool":
        out = npz_bytes({**arrays, "spacing": np.ones(3, dtype=bool)})
    elif mutation.startswith("flipcd"):
        out = flip_bytes(data, rng, lo=central_dir_start(data))
    elif mutation.startswith("flip"):
        out = flip_bytes(data, rng)
    elif mutation.startswith("trunc"):
        out = data[: rng.randrange(1, len(data))]
    elif mutation == "empty":
        out = b""
    elif mutation == "encrypted":
        out = zip_flag(data, 0x1)
    elif mutation == "method99":
        out = zip_method(data, 99)
    elif mutation == "nonutf8":
        out = zip_rename_byte(data, f"{main}.npy", utf8_flag=True)
    elif mutation == "cp437name":
        out = zip_rename_byte(data, f"{main}.npy", utf8_flag=False)
    elif mutation.startswith("deflate"):
        raw = npz_bytes(arrays, compressed=True)
        m = next(m for m in zip_members(raw) if m["name"] == f"{main}.npy".encode())
        b = bytearray(raw)
        start, size = int(m["data"]), int(m["csize"])
        if mutation == "deflate0":  # the first block's type bits: 'invalid block type'
            b[start] ^= 0x06
        elif mutation == "deflate1":  # three bytes in the middle of the stream
            for pos in rng.sample(range(start + size // 4, start + 3 * size // 4), 3):
                b[pos] ^= rng.randrange(1, 256)
        else:  # one byte near the end
            b[start + size - 3] ^= rng.randrange(1, 256)
        out = bytes(b)
    elif mutation.startswith("npyheader"):
        members = {f"{k}.npy": npy_bytes(v) for k, v in arrays.items()}
        members[f"{main}.npy"] = damage_npy_header(members[f"{main}.npy"], None if mutation.endswith("brace") else rng)
        out = zip_of(members)
    else:
        raise AssertionError(mutation)
    dest.write_bytes(out)


def mutate_npy(base: Path, mutation: str, dest: Path) -> None:
    data = base.read_bytes()
    volumes = np.load(base)
    rng = _rng("npy", mutation)
    if mutation == "valid":
        out = data
    elif mutation in ("bigendian", "native", "bigendian_f4", "native_f4"):
        order = ">" if mutation.startswith("big") else "<"
        out = npy_bytes(
            swap_order({"volumes": volumes}, order, "npy", float_volumes=mutation.endswith("f4"))["volumes"]
        )
    elif mutation.startswith("flip"):
        out = flip_bytes(data, rng)
    elif mutation.startswith("trunc"):
        out = data[: rng.randrange(1, len(data))]
    elif mutation == "empty":
        out = b""
    elif mutation.startswith("npyheader"):
        out = damage_npy_header(data, None if mutation.endswith("brace") else rng)
    else:
        raise AssertionError(mutation)
    dest.write_bytes(out)


def mutate_folder(kind: str, base: Path, mutation: str, dest: Path) -> None:
    shutil.copytree(base, dest)
    rng = _rng(kind, mutation)
    target = sorted((dest / "cam0").iterdir())[0] if mutation.startswith("img_") else dest / "cameras.json"
    data = target.read_bytes()
    if mutation == "valid":
        return
    if mutation.endswith("_random"):
        out = rng.randbytes(len(data))
    elif mutation.endswith("_empty"):
        out = b""
    elif "_flip" in mutation:
        out = flip_bytes(data, rng)
    elif "_trunc" in mutation:
        out = data[: rng.randrange(1, len(data))]
    elif mutation == "json_nonutf8":
        out = data.replace(b'"cam0"', b'"cam\xff0"', 1)
    elif mutation == "json_bool_bounds":
        meta = json.loads(data)
        meta["bounds"] = [[False] * 3, [True] * 3]
        out = json.dumps(meta).encode()
    else:
        raise AssertionError(mutation)
    target.write_bytes(out)


TOML_TEXT = """# a small valid config: a short fit
[em]
iterations = 2

[init]
method = "staged"  # the quick start

[pose]
final_iterations = 2
"""


def mutate_toml(mutation: str, dest: Path) -> None:
    data = TOML_TEXT.encode()
    rng = _rng("toml", mutation)
    if mutation == "valid":
        out = data
    elif mutation.startswith("flip"):
        out = flip_bytes(data, rng)
    elif mutation.startswith("trunc"):
        out = data[: rng.randrange(1, len(data))]
    elif mutation.startswith("random"):
        out = rng.randbytes(200)
    elif mutation == "nonutf8":
        out = data.replace(b"a short fit", b"a short \xff fit")
    elif mutation == "utf16":
        out = TOML_TEXT.encode("utf-16")
    elif mutation == "bool_option":
        out = data.replace(b"iterations = 2", b"iterations = true", 1)
    else:
        raise AssertionError(mutation)
    dest.write_bytes(out)


# ----------------------------------------------------------------------------------------------------------------
# The driver (a separate process: one torch import for every case)
# ----------------------------------------------------------------------------------------------------------------


class CaseTimeout(BaseException):
    """Raised by SIGALRM in the case that runs too long (BaseException: nothing in the CLI swallows it)."""


def _write_folder(sil: Path, folder: Path, kind: str) -> None:
    from PIL import Image

    arrays = np.load(sil)
    masks, k, rt = arrays["masks"], arrays["K"], arrays["Rt"]
    folder.mkdir()
    cams = [{"name": f"cam{c}", "K": k[c].tolist(), "R": rt[c, :, :3].tolist(), "t": rt[c, :, 3].tolist()}
            for c in range(masks.shape[1])]  # fmt: skip
    meta = {"bounds": arrays["bounds"].tolist(), "resolution": [int(v) for v in arrays["resolution"]], "cameras": cams}
    (folder / "cameras.json").write_text(json.dumps(meta))
    suffix = FOLDER_KINDS[kind]
    for c in range(masks.shape[1]):
        (folder / f"cam{c}").mkdir()
        for t in range(masks.shape[0]):
            m = masks[t, c].astype(bool)
            if kind.endswith("16be"):
                im = Image.fromarray((m * 65535).astype(">u2"))  # I;16B: a big-endian (MM) TIFF
            elif kind.endswith("16le") or kind.endswith("pgm16"):
                im = Image.fromarray((m * 65535).astype("<u2"))  # I;16: II TIFF; a 16-bit PGM is big-endian
            else:
                im = Image.fromarray((m * 255).astype(np.uint8))
            im.save(folder / f"cam{c}" / f"{t}{suffix}")


def _compare_to_base(kind: str, mutant: Path, base: Path, mutation: str) -> str:
    """For a case that exited 0: does the mutant hold the same data as the valid file? ("same", "different: ...",
    or "unreadable: ..." by numpy / PIL / json / tomllib)."""
    try:
        if kind in MAIN_MEMBER:
            with np.load(io.BytesIO(canonical_npz(base, kind)), allow_pickle=False) as z:  # what was damaged
                want = {k: z[k] for k in z.files}
            with np.load(mutant, allow_pickle=False) as z:
                got = {k: z[k] for k in z.files}
            if set(got) != set(want):
                return f"different: keys {sorted(set(got) ^ set(want))}"
            bad = [
                k
                for k in want
                if got[k].shape != want[k].shape
                or not np.array_equal(
                    got[k].astype(want[k].dtype) if got[k].dtype.kind == want[k].dtype.kind else got[k],
                    want[k],
                    equal_nan=want[k].dtype.kind in "fc"
                    and got[k].dtype.kind in "fc",  # a result's margin: NaN off the object
                )
            ]
            return f"different: values of {bad}" if bad else "same"
        if kind == "npy":
            got, want = np.load(mutant), np.load(base)
            return "same" if got.shape == want.shape and np.array_equal(got, want) else "different: values"
        if kind.startswith("folder_"):
            from PIL import Image

            if mutation.startswith("json_"):
                same = json.loads((mutant / "cameras.json").read_text()) == json.loads(
                    (base / "cameras.json").read_text()
                )
                return "same" if same else "different: cameras.json parses to other values"
            name = sorted((base / "cam0").iterdir())[0].name
            with Image.open(mutant / "cam0" / name) as a, Image.open(base / "cam0" / name) as b:
                return "same" if np.array_equal(np.asarray(a), np.asarray(b)) else "different: pixel values"
        if kind == "toml":
            import tomllib

            same = tomllib.loads(mutant.read_text()) == tomllib.loads(TOML_TEXT)
            return "same" if same else "different: parses to other options"
    except Exception as err:  # noqa: BLE001 - a report, not a check
        return f"unreadable: {type(err).__name__}: {str(err)[:120]}"
    return "n/a"


def _where(err: BaseException, pkg: Path) -> dict[str, str]:
    import traceback

    frames = traceback.extract_tb(err.__traceback__)
    ours = [f for f in frames if Path(f.filename).resolve().is_relative_to(pkg)]
    info = {"type": f"{type(err).__module__}.{type(err).__qualname__}".removeprefix("builtins."),
            "message": str(err)[:300]}  # fmt: skip
    if ours:

        def name(f) -> str:
            return ".".join(Path(f.filename).resolve().relative_to(pkg.parent).with_suffix("").parts) + "." + f.name

        f = ours[-1]
        info["artiseg_frame"] = f"{name(f)} (line {f.lineno}): {f.line}"
        info["artiseg_chain"] = " > ".join(f"{name(g)}:{g.lineno}" for g in ours)
    if frames:
        f = frames[-1]
        info["raised_in"] = f"{Path(f.filename).name}:{f.lineno} {f.name}: {f.line}"
    return info


def _run_case(cli_main, case: Case, argv: list[str], pkg: Path, case_dir: Path) -> dict:
    import signal
    import tempfile
    import traceback
    import warnings

    def alarm(signum, frame):
        raise CaseTimeout

    record: dict = {}
    cap = tempfile.TemporaryFile(mode="w+b")
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    os.dup2(cap.fileno(), 1)
    err_cap = tempfile.TemporaryFile(mode="w+b")
    os.dup2(err_cap.fileno(), 2)
    old = signal.signal(signal.SIGALRM, alarm)
    cwd = os.getcwd()
    os.chdir(case_dir)
    tic = time.perf_counter()
    try:
        with warnings.catch_warnings():  # a fresh process shows each warning once: so does every case
            signal.setitimer(signal.ITIMER_REAL, case.limit_s)
            try:
                rc = cli_main(argv)
            except SystemExit as exc:  # argparse
                rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            except CaseTimeout:
                rc = "timeout"
            except BaseException as exc:  # what the console script would print: a traceback, exit 1
                rc = 1
                sys.stderr.write(traceback.format_exc())
                record["exception"] = _where(exc, pkg)
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
    finally:
        record["seconds"] = round(time.perf_counter() - tic, 3)
        os.chdir(cwd)
        signal.signal(signal.SIGALRM, old)
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])
    with err_cap, cap:
        err_cap.seek(0)
        record["stderr"] = err_cap.read().decode("utf-8", "replace")
        cap.seek(0)
        record["stdout_tail"] = cap.read().decode("utf-8", "replace")[-300:]
    record["rc"] = rc
    return record


def _hidden(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*")) if folder.exists() else []


def driver(work: Path) -> None:
    import artiseg  # the package under test
    from artiseg.cli import main as cli_main

    pkg = Path(artiseg.__file__).resolve().parent
    base = work / "base"
    base.mkdir(parents=True)
    t0 = time.perf_counter()
    build = [
        ["synth", "arm", "--grid", str(GRID), "--frames", str(FRAMES), "--out", f"{base}/scene.npz"],
        [
            "synth",
            "arm",
            "--grid",
            str(GRID),
            "--frames",
            str(FRAMES),
            "--cameras",
            str(CAMERAS),
            "--image-size",
            str(IMAGE),
            "--out",
            f"{base}/silnpz.npz",
        ],  # fmt: skip
        ["fit", f"{base}/scene.npz", "--parts", "3", "--out", f"{base}/res.npz", "--quiet"],
        ["carve", f"{base}/silnpz.npz", "--out", f"{base}/hulls.npz", "--quiet"],
    ]
    for argv in build:
        rec = _run_case(cli_main, Case("build", "build", "build", "ok", ()), argv, pkg, base)
        if rec["rc"] != 0:
            raise SystemExit(f"building {argv} failed: {rec}")
    np.save(base / "npy.npy", np.load(base / "scene.npz")["volumes"])
    for kind in FOLDER_KINDS:
        _write_folder(base / "silnpz.npz", base / kind, kind)
    (base / "toml.toml").write_text(TOML_TEXT)
    # the result must be exportable, or every export case would be refused for the wrong reason
    labels = artiseg.FitResult.load(base / "res.npz").labels
    assert all(int((labels == i).sum()) > 0 for i in (1, 2, 3)), "the base fit left a part empty"
    build_s = time.perf_counter() - t0

    mutants = work / "mutants"
    mutants.mkdir()
    made: dict[tuple[str, str], Path] = {}
    base_of = {"scene": base / "scene.npz", "silnpz": base / "silnpz.npz", "result": base / "res.npz",
               "hulls": base / "hulls.npz", "npy": base / "npy.npy", "toml": base / "toml.toml",
               **{k: base / k for k in FOLDER_KINDS}}  # fmt: skip

    def mutant(kind: str, mutation: str) -> Path:
        key = (kind, mutation)
        if key not in made:
            src = base_of[kind]
            dest = mutants / f"{kind}-{mutation}{src.suffix}"
            if kind in MAIN_MEMBER:
                mutate_npz(kind, src, mutation, dest)
            elif kind == "npy":
                mutate_npy(src, mutation, dest)
            elif kind.startswith("folder_"):
                mutate_folder(kind, src, mutation, dest)
            elif kind == "toml":
                mutate_toml(mutation, dest)
            made[key] = dest
        return made[key]

    results = {}
    for case in CASES:
        case_dir = work / "cases" / case.id
        out = case_dir / "out"
        out.mkdir(parents=True)
        path = mutant(case.kind, case.mutation) if case.kind != "args" else None
        argv = [a.format(**{"in": path, "out": out, "base": base}) for a in case.argv]
        rec = _run_case(cli_main, case, argv, pkg, case_dir)
        rec["argv"] = argv
        rec["leftovers"] = _hidden(case_dir)  # the output folder and the working directory
        rec["outputs"] = sorted(p.name for p in out.iterdir())
        if rec["rc"] == 0 and path is not None and not case.mutation.startswith(TRANSFORMS):
            rec["data"] = _compare_to_base(case.kind, path, base_of[case.kind], case.mutation)
        results[case.id] = rec
    import hashlib

    digests = {kind: hashlib.sha256(canonical_npz(path, kind)).hexdigest()[:16] for kind, path in base_of.items()
               if kind in MAIN_MEMBER}  # fmt: skip
    results["_meta"] = {"canonical_sha256": digests, "artiseg": str(pkg), "build_s": round(build_s, 2),
                        "total_s": round(time.perf_counter() - t0, 2), "python": sys.version.split()[0],
                        "beside_inputs": _hidden(mutants) + _hidden(base)}  # fmt: skip
    (work / "results.json").write_text(json.dumps(results, indent=1, default=str))


def problems_of(case: Case, rec: dict) -> list[str]:
    """What is wrong with one case's outcome (empty: the promise holds)."""
    rc, err = rec["rc"], rec["stderr"]
    lines = [line for line in err.splitlines() if line.strip()]
    problems = []
    if rc == "timeout":
        problems.append(f"still running after {case.limit_s} s")
    elif rc not in (0, 2):
        problems.append(f"exit code {rc}, not 0 or 2")
    if "Traceback" in err:
        problems.append("a traceback on stderr")
    if case.expect == "ok" and rc != 0:
        problems.append("valid data (big-endian byte order or a control) must load: exit 0 required")
    if case.expect == "error" and rc != 2:
        problems.append("this input must be refused: exit 2 required")
    if rc == 2:
        if len(lines) != 1:
            problems.append(f"{len(lines)} non-empty stderr lines, not 1")
        elif not lines[0].startswith("artiseg: error: "):
            problems.append("the error line does not start with 'artiseg: error: '")
        if rec["outputs"]:
            problems.append(f"a refused command left output(s) {rec['outputs']}")
    if rc == 0 and case.kind != "args" and not rec["outputs"] and not case.consumer.startswith("eval"):
        problems.append("exit 0 but no output written")
    if rec["leftovers"]:
        problems.append(f"temporary files left behind: {rec['leftovers']}")
    data = rec.get("data", "")
    if (
        rc == 0
        and data.startswith("different")
        and case.kind in MAIN_MEMBER
        and case.mutation.startswith(CRC_PROTECTED)
    ):
        problems.append(f"a corrupted zip member (its CRC-32 no longer matches) was accepted: {data}")
    return problems


# ----------------------------------------------------------------------------------------------------------------
# The tests
# ----------------------------------------------------------------------------------------------------------------

if __name__ != "__main__":
    import pytest

    pytestmark = pytest.mark.slow  # one driver process of about a minute for all cases

    @pytest.fixture(scope="module")
    def run(tmp_path_factory):
        work = tmp_path_factory.mktemp("damaged")
        env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"), PYTHONWARNINGS="")
        proc = subprocess.run([sys.executable, __file__, "--driver", str(work)], env=env, capture_output=True,
                              text=True, timeout=900)  # fmt: skip
        assert proc.returncode == 0, f"the driver failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
        results = json.loads((work / "results.json").read_text())
        return work, results

    def _explain(rec: dict) -> str:
        exc = rec.get("exception")
        where = (
            (
                f"\n  raised: {exc['type']}: {exc['message']}\n  at {exc.get('artiseg_frame')}\n  chain: "
                f"{exc.get('artiseg_chain')}\n  deepest: {exc.get('raised_in')}"
            )
            if exc
            else ""
        )
        return f"rc={rec['rc']} argv={' '.join(map(str, rec['argv']))}\n  stderr: {rec['stderr'][-1500:]!r}{where}"

    @pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
    def test_case(run, case: Case):
        _, results = run
        rec = results[case.id]
        problems = problems_of(case, rec)
        assert not problems, "; ".join(problems) + "\n" + _explain(rec)

    def test_nothing_written_beside_inputs(run):
        _, results = run
        assert not results["_meta"]["beside_inputs"], results["_meta"]["beside_inputs"]

    def test_entry_point_matches_driver(run):
        """The real console script (``artiseg``, i.e. ``artiseg.cli:main``) on one case: the same exit code and the
        same kind of stderr as the in-process driver recorded."""
        work, results = run
        rec = results[ENTRY_POINT_CASE]
        script = Path(sys.executable).with_name("artiseg")
        cmd = (
            [str(script)]
            if script.exists()
            else [sys.executable, "-c", "import sys; from artiseg.cli import main; sys.exit(main())"]
        )
        argv = [a.replace("/cases/" + ENTRY_POINT_CASE + "/out", "/entry") for a in map(str, rec["argv"])]
        (work / "entry").mkdir(exist_ok=True)
        proc = subprocess.run([*cmd, *argv], capture_output=True, text=True, timeout=120,
                              env=dict(os.environ, OMP_NUM_THREADS="1"))  # fmt: skip
        assert proc.returncode == rec["rc"], (proc.returncode, proc.stderr[-2000:], rec)
        assert ("Traceback" in proc.stderr) == ("Traceback" in rec["stderr"])
        assert proc.stderr.strip().splitlines()[-1] == rec["stderr"].strip().splitlines()[-1]


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--driver":
        driver(Path(sys.argv[2]))
    else:
        sys.exit("usage: python test_damaged_files.py --driver WORKDIR (or run it with pytest)")
