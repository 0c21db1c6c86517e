"""Small files that describe huge arrays are refused from what they describe, before anything is allocated: one
line ``error: FILE: FIELD has SHAPE ... (N GiB); at most M are allowed`` and exit 2. The files that exhausted memory
(:data:`CASES`) are refused in one process limited to :data:`ADDRESS_SPACE` bytes of address space, where
allocating what a file asks for fails; the YAML bounds, the other world arrays and SWAE configs in this one."""

from __future__ import annotations

import io
import json
import os
import resource
import shutil
import struct
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml

import vertiadaptor
from bag_files import drive_bag
from vertiadaptor.embed.swae import SWAE, SWAEConfig, save_swae
from vertiadaptor.errors import InputError
from vertiadaptor.files import MAX_YAML_DEPTH, read_yaml
from vertiadaptor.models import VA, VAConfig, save_model
from vertiadaptor.worlds import World, generate_world

ADDRESS_SPACE = 3 * 2**30
"""the address-space limit of the refused commands: over three times the 0.85 GiB the seven of them reach in one
process (torch imported), and below what any of the files asks for (3.35 GiB and more)"""

_CHILD = """
import contextlib, io, json, sys, traceback
from vertiadaptor.cli import main
out = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except BaseException:
            traceback.print_exc()
            code = None
    out.append([code, err.getvalue()])
print(json.dumps(out))
"""
"""one process that runs each command (``main(argv)``) in turn: its exit code (None: it raised) and stderr"""


def _run_limited(commands: list[list[str]]) -> list[tuple[int | None, str]]:
    """(exit code, stderr) of each ``vertiadaptor ARGV`` in one process under :data:`ADDRESS_SPACE` (one torch
    thread, two malloc arenas)."""
    src = str(Path(vertiadaptor.__file__).parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1", "MALLOC_ARENA_MAX": "2"}
    done = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(commands)], capture_output=True, text=True,
                          env=env, timeout=600,
                          preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE,) * 2))
    assert done.returncode == 0, (done.returncode, done.stderr[-3000:])
    return [tuple(r) for r in json.loads(done.stdout.strip().splitlines()[-1])]


def _npy_header(shape: tuple[int, ...], descr: str = "<f4") -> bytes:
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(out, {"descr": descr, "fortran_order": False, "shape": shape})
    return out.getvalue()


def _world_bomb(folder: Path, _) -> tuple[list[str], Path, str]:
    """A world file whose ``heights.npy`` header claims 30000 x 30000 float32 (3.35 GiB) over 1 KiB of zeros:
    numpy allocates the whole array from the header before it reads the data."""
    valid = generate_world("low", "rigid", 0, size_m=8.0).save(folder / "ok")
    bomb = folder / "bomb.world.npz"
    with zipfile.ZipFile(valid) as src, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as dst:
        for name in src.namelist():
            dst.writestr(name, _npy_header((30000, 30000)) + bytes(1024) if name == "heights.npy" else src.read(name))
    assert bomb.stat().st_size < 4096
    return (["worlds", "info", str(bomb)], bomb,
            "heights has 30000 x 30000 values (3.35 GiB); at most 16,785,409 are allowed")


def _long_bag(folder: Path, _) -> tuple[list[str], Path, str]:
    """A bag of three poses and commands over 1e8 s, imported with --gap-s 1e9: one piece of a billion steps."""
    bag = drive_bag(folder / "long", [1.0, 5e7, 1e8])
    site = World(heights=np.zeros((41, 41), np.float32), patch_class=np.ones((1, 1), np.uint8),
                 patch_friction=np.ones((1, 1), np.float32), patch_hardness=-np.ones((1, 1), np.int8),
                 level="low", seed=0, name="site", kind="rigid", cell_m=0.5).save(folder / "site")
    return (["dataset", "import-rosbag", str(bag), "--out", str(folder / "d.zarr"), "--world", str(site),
             "--odom-topic", "/odom", "--cmd-topic", "/cmd", "--gap-s", "1e9"], bag,
            "the drive resampled every 0.1 s (pauses up to gap_s 1e+09 s bridged) has 999999991 steps (74.5 GiB); "
            "at most 1,000,000 are allowed")


def _verti_bench_folder(folder: Path, verti_bench_dir: Path) -> tuple[Path, Path, dict]:
    """(folder, config file, parsed config) of a copy of Verti-Bench world 11 (the config left to write)."""
    (folder / "vb" / "Worlds").mkdir(parents=True)
    (folder / "vb" / "Configs" / "Final").mkdir(parents=True)
    shutil.copy(verti_bench_dir / "Worlds" / "11.bmp", folder / "vb" / "Worlds" / "11.bmp")
    cfg = yaml.safe_load((verti_bench_dir / "Configs" / "Final" / "config11_low.yaml").read_text())
    return folder / "vb", folder / "vb" / "Configs" / "Final" / "config11_low.yaml", cfg


def _import_11(src: Path, folder: Path) -> list[str]:
    return ["worlds", "import-verti-bench", str(src), "--out", str(folder / "out"), "--ids", "11",
            "--terrain-scale", "0.1"]


def _laughs(levels: int = 9) -> str:
    """YAML anchors ``l0`` .. ``l{levels-1}``, each a list of nine aliases of the one before: 9^levels strings."""
    lines = ["l0: &l0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    lines += [f"l{k}: &l{k} [{', '.join([f'*l{k - 1}'] * 9)}]" for k in range(1, levels)]
    return "\n".join(lines) + "\n"


def _laughing_config(folder: Path, verti_bench_dir: Path) -> tuple[list[str], Path, str]:
    """World 11's config with ``obstacle_density`` a 9^9 alias tree (under 1 KiB of YAML): the metadata of the
    world would be its 387 million strings."""
    src, config, cfg = _verti_bench_folder(folder, verti_bench_dir)
    cfg.pop("obstacle_density", None)
    assert len(_laughs()) < 1024
    config.write_text(yaml.safe_dump(cfg) + _laughs() + "obstacle_density: *l8\n")
    return _import_11(src, folder), config, "YAML expands to more than 1,000,000 values with its aliases"


def _bmp_header(width: int, height: int) -> bytes:
    """An 8-bit paletted BMP's file and info headers and its grey palette (no pixels)."""
    offset = 14 + 40 + 256 * 4
    info = struct.pack("<IiiHHIIiiII", 40, width, height, 1, 8, 0, 0, 2835, 2835, 256, 0)
    palette = b"".join(bytes((g, g, g, 0)) for g in range(256))
    return b"BM" + struct.pack("<IHHI", 0, 0, 0, offset) + info + palette


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_header(width: int, height: int) -> bytes:
    """A grey 8-bit PNG: its signature, IHDR, an empty IDAT and IEND (no pixels)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", b"") + _png_chunk(b"IEND", b"")


def _huge_image(header):
    def build(folder: Path, verti_bench_dir: Path) -> tuple[list[str], Path, str]:
        """World 11 with a height image whose header claims 100000 x 100000 pixels."""
        src, config, cfg = _verti_bench_folder(folder, verti_bench_dir)
        config.write_text(yaml.safe_dump(cfg))
        image = src / "Worlds" / "11.bmp"
        image.write_bytes(header(100000, 100000))
        return (_import_11(src, folder), image,
                "height image has 100000 x 100000 pixels (74.5 GiB); at most 16,785,409 are allowed")
    return build


def _huge_model(field: str, value: int, count: str):
    def build(folder: Path, _) -> tuple[list[str], Path, str]:
        """A tiny VA run whose model.json asks for ``field`` = ``value``."""
        run = folder / "run"
        save_model(VA(VAConfig(k=3, hidden=12, embed_hidden=8)), run)
        meta = json.loads((run / "model.json").read_text())
        meta["model"][field] = value
        (run / "model.json").write_text(json.dumps(meta))
        return (["adapt", "--run", str(run), "--data", str(folder / "none.zarr"), "--episode", "e", "--out",
                 str(folder / "adapted")], run / "model.json", f"model has {count} parameters")
    return build


CASES = {
    "a world of 30000 x 30000 heights": _world_bomb,
    "a bag of 3 poses over 1e8 s, gap 1e9 s": _long_bag,
    "a config of a billion laughs": _laughing_config,
    "a BMP of 100000 x 100000 pixels": _huge_image(_bmp_header),
    "a PNG of 100000 x 100000 pixels": _huge_image(_png_header),
    "model.json k = 10^9": _huge_model("k", 10**9, "846000001328"),
    "model.json hidden = 10^7": _huge_model("hidden", 10**7, "900001020001346"),
}


@pytest.fixture(scope="module")
def under_limit(tmp_path_factory, verti_bench_dir) -> dict[str, tuple[Path, str, int | None, str, Path]]:
    """Case -> (the file the error names, the problem, exit code, stderr, the case's folder): every case of
    :data:`CASES` built, then run in one process under :data:`ADDRESS_SPACE`."""
    folders = {name: tmp_path_factory.mktemp("bomb") for name in CASES}
    built = {name: build(folders[name], verti_bench_dir) for name, build in CASES.items()}
    results = _run_limited([argv for argv, _, _ in built.values()])
    return {name: (path, problem, *result, folders[name])
            for (name, (_, path, problem)), result in zip(built.items(), results)}


@pytest.mark.parametrize("case", list(CASES))
def test_a_small_file_describing_a_huge_array_is_refused_before_allocating_it(case, under_limit):
    path, problem, code, stderr, folder = under_limit[case]
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1, stderr[-3000:]
    assert lines[0].startswith(f"error: {path}: ") and problem in lines[0], lines[0]
    assert not (folder / "out").exists() and not (folder / "d.zarr").exists()


@pytest.mark.parametrize("member, shape, descr, problem", [
    ("patch_class.npy", (100000, 100000), "|u1", "patch_class has 100000 x 100000 values (9.31 GiB)"),
    ("meta.npy", (1000,), "<U1000000", "meta has 4000000000 bytes (3.73 GiB); at most 4,194,304 are allowed"),
])
def test_every_array_of_a_world_file_is_bounded(member, shape, descr, problem, tmp_path, refused):
    valid = generate_world("low", "rigid", 0, size_m=8.0).save(tmp_path / "ok")
    bomb = tmp_path / "bomb.world.npz"
    with zipfile.ZipFile(valid) as src, zipfile.ZipFile(bomb, "w") as dst:
        for name in src.namelist():
            dst.writestr(name, _npy_header(shape, descr) if name == member else src.read(name))
    assert problem in refused(["worlds", "info", str(bomb)], str(bomb))


@pytest.mark.parametrize("text, problem", [
    ("- " * 50000 + "x\n", f"YAML nested deeper than {MAX_YAML_DEPTH} levels (at line 1)"),
    ("a: " + "{b: " * 50000 + "1" + "}" * 50000 + "\n", f"YAML nested deeper than {MAX_YAML_DEPTH} levels (at line 1)"),
    ("a:\n" + "".join("  " * k + "- x:\n" for k in range(1, 200)),
     f"YAML nested deeper than {MAX_YAML_DEPTH} levels (at line 33)"),
    (_laughs(7) + "x: *l6\n", "YAML expands to more than 1,000,000 values with its aliases (at line 7)"),
])
def test_yaml_deeper_or_larger_than_the_bounds_is_refused_without_recursion(text, problem, tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as e:
        read_yaml(path)
    assert e.value.path == path and problem in e.value.problem


def test_yaml_within_the_bounds_reads_as_before(tmp_path):
    path = tmp_path / "c.yaml"
    deep = MAX_YAML_DEPTH - 1  # lists in the document's mapping
    path.write_text(_laughs(5) + "x: *l4\n" + "deep: " + "[" * deep + "]" * deep + "\n")
    loaded = read_yaml(path)
    assert len(loaded["x"]) == 9 and loaded["x"][0][0][0][0] == ["lol"] * 9
    depth, node = 0, loaded["deep"]
    while node:
        depth, node = depth + 1, node[0]
    assert depth == deep - 1  # the innermost list is empty


@pytest.mark.parametrize("change, problem", [
    (lambda c: {**c, "channels": [10**5] * len(c["channels"])}, "config has 830209550065 parameters (3.09e+03 GiB)"),
    (lambda c: {**c, "latent_dim": 10**9}, "config has 4097000273641 parameters"),
])
def test_an_swae_model_json_asking_for_a_huge_network_is_refused_before_building_it(change, problem, recorded_dataset,
                                                                                    tmp_path, refused):
    ckpts = {m: save_swae(SWAE(SWAEConfig(modality=m)), tmp_path / m) for m in ("elevation", "semantic")}
    meta_path = ckpts["elevation"] / "model.json"
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "config": change(meta["config"])}))
    assert problem in refused(["embed", "show", "--data", str(recorded_dataset.path), "--elevation",
                               str(ckpts["elevation"]), "--semantic", str(ckpts["semantic"]), "--out",
                               str(tmp_path / "e.png")], str(meta_path))
