"""Pack the scene cache of some suites into one compressed file that can travel to a machine without the
LIBERO asset packages (e.g. the GPU machine, whose calls carry at most 64 MiB), and unpack it there.

    python -m mjx_tasks.assets.carry pack --suites libero_spatial --out .carry/libero_spatial.tar.xz
    python -m mjx_tasks.assets.carry unpack .carry/libero_spatial.tar.xz
    python -m mjx_tasks.eval.carry pack --suites libero_spatial --axes all --out .carry/libero_spatial-plus.tar.xz
    python -m mjx_tasks.assets.carry pack --suites libero_object --union --out .carry/libero_object-union.tar.xz
    python -m mjx_tasks.eval.carry pack --protocol libero-plus --suites libero_spatial --out .carry/refplus_spatial.tar.xz

A pack holds, per task, its JSON and init states, and per scene its robot.json and compact bundle (MJB
with the default edits): everything `LiberoEnv` reads. The raw scene XML stays behind. With `union`, tasks
that have a union scene (mjx_tasks.assets.scene_union) travel as that scene and its description instead of
their own scenes: what `EnvConfig(union_scene=True)` reads. With `--protocol libero-plus` (through
mjx_tasks.eval.carry) it also holds the imported LIBERO-Plus task table, which carries the reference's
rewritten instructions: the pack is for your machines, never for the repository.
"""
from __future__ import annotations

import argparse
import io
import json
import lzma
import tarfile
import time
from pathlib import Path
from typing import Callable, Mapping, Sequence

from mjx_tasks.assets import paths, scene, scene_union
from mjx_tasks.assets.export import export_task
from mjx_tasks.assets.suites import get_suite, parse_tasks


def pack(suites: list[str], out: Path, edits: scene.SceneEdits = scene.DEFAULT_EDITS,
         union: bool = False, scene_edits: Mapping[str, scene.SceneEdits] | None = None,
         extra: Sequence[tuple[str, bytes]] = ()) -> dict[str, int]:
    """Write the pack of `suites` to `out`; returns the bundle size per scene. `scene_edits` {scene id:
    edits} overrides `edits` for those scenes; `extra` adds (name under the cache root, content) files, e.g.
    the LIBERO-Plus task table."""
    root = paths.cache_root()
    files, sizes = pack_files(suites, edits, union, scene_edits)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    # preset 9: its 64 MiB window spans a whole bundle, so scenes after the first cost only what they do not
    # share with it (meshes, textures): two libero_object scenes take 10.6 MB, not 20.7 MB at preset 6
    with lzma.open(tmp, "wb", preset=9) as xz, tarfile.open(fileobj=xz, mode="w") as tar:
        for f in files:
            tar.add(f, arcname=str(f.relative_to(root)))
        for name, data in extra:
            info = tarfile.TarInfo(name)
            info.size, info.mode, info.mtime = len(data), 0o644, int(time.time())
            tar.addfile(info, io.BytesIO(data))
    tmp.replace(out)
    return sizes


def pack_files(suites: list[str], edits: scene.SceneEdits = scene.DEFAULT_EDITS, union: bool = False,
               scene_edits: Mapping[str, scene.SceneEdits] | None = None) -> tuple[list[Path], dict[str, int]]:
    """The cache files a pack of `suites` holds (bundles built where missing), and the bundle size per scene."""
    files: list[Path] = []
    scenes: set[str] = set()
    for entry in suites:
        s, _, sel = entry.partition(":")  # "libero_object:0-2" packs only those tasks (and their scenes)
        for t in parse_tasks(sel or None, get_suite(s)):
            spec_path = export_task(s, t)
            files += [spec_path, spec_path.with_name(f"{t:02d}_init.npy")]
            group = scene_union.group_of(s, t) if union else None
            if group is None:
                scenes.add(json.loads(spec_path.read_text())["scene"])
            else:       # the task's union scene and its description instead of its own scene
                scenes.add(scene_union.load(group)["scene"])
                if scene_union.description_path(group) not in files:
                    files.append(scene_union.description_path(group))
    sizes = {}
    for sid in sorted(scenes):
        e = (scene_edits or {}).get(sid, edits)
        scene.load_model(sid, e)  # builds the bundle if missing
        bundle = scene.bundle_path(sid, e)
        files += [paths.scene_dir() / sid / "robot.json", bundle]
        sizes[sid] = bundle.stat().st_size
    return files, sizes


def check(suites: list[str], edits: scene.SceneEdits = scene.DEFAULT_EDITS, union: bool = False) -> str:
    """What a pack of `suites` would hold is in this cache (a machine that cannot export, e.g. the GPU one,
    has what a run reads): a one-line summary, or FileNotFoundError naming the first file that is missing."""
    try:
        files, sizes = pack_files(suites, edits, union)
    except ImportError as e:    # a task spec is missing, and the LIBERO packages that export it too
        raise FileNotFoundError(f"a task of {', '.join(suites)} is not in the cache and cannot be exported here "
                                f"({e})") from None
    missing = [f for f in files if not f.exists()]
    if missing:
        raise FileNotFoundError(f"{missing[0]} is not in the cache")
    return f"{len(files)} files, {len(sizes)} scene bundle(s) present"


def unpack(archive: Path) -> Path:
    root = paths.cache_root()
    root.mkdir(parents=True, exist_ok=True)
    with lzma.open(archive, "rb") as xz:
        data = io.BytesIO(xz.read())
    with tarfile.open(fileobj=data, mode="r") as tar:
        for member in tar.getmembers():
            target = (root / member.name).resolve()
            if not str(target).startswith(str(root.resolve())) or not member.isfile():
                raise ValueError(f"refusing to unpack {member.name!r} outside the cache")
        tar.extractall(root, filter="data")
    return root


def main(argv: list[str] | None = None, axes_edits: Callable[[str], dict] | None = None,
         reference_needs: Callable[[list[str], str | None], tuple[dict[str, dict], list[tuple[str, bytes]]]]
         | None = None) -> None:
    """The CLI. `axes_edits` maps an --axes value to the SceneEdits fields those LIBERO-Plus axes need;
    `reference_needs(suites, table)` gives what `eval.py --protocol libero-plus` reads for the suites: the
    SceneEdits fields per scene and extra files. The assets import no perturbation code, so both are passed
    in (by mjx_tasks.eval.carry)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    which = argparse.ArgumentParser(add_help=False)   # the scenes a pack holds (or a check looks for)
    which.add_argument("--suites", default="libero_spatial", help="e.g. 'libero_spatial,libero_goal' or, for a "
                       "subset of tasks, 'libero_object:0-2'")
    which.add_argument("--axes", default=None,
                       help="the bundles built with the scene edits these LIBERO-Plus axes need (e.g. 'all'; "
                            "perturbations.cells.env_requirements; run it as python -m mjx_tasks.eval.carry) "
                            "instead of the default ones")
    which.add_argument("--union", action="store_true",
                       help="tasks that have a union scene (libero_object's, libero_10's 0,1,4,7 and 2,8) as "
                            "that scene, for EnvConfig(union_scene=True), instead of their own scenes")
    pk = sub.add_parser("pack", parents=[which])
    pk.add_argument("--out", required=True, type=Path)
    pk.add_argument("--protocol", default="bands", choices=["bands", "libero-plus"],
                    help="libero-plus: what `eval.py --protocol libero-plus` reads: the imported task table "
                         "(as libero_plus/tasks.json) and each scene's bundle with the edits of its reference "
                         "tasks' axes (run it as python -m mjx_tasks.eval.carry)")
    pk.add_argument("--table", default=None, help="--protocol libero-plus: the task table (default: the cache's)")
    up = sub.add_parser("unpack")
    up.add_argument("archive", type=Path)
    sub.add_parser("check", parents=[which],
                   help="exit 1 in one line if this cache lacks what such a pack holds (before a GPU chain starts)")
    a = p.parse_args(argv)
    if a.cmd == "check":
        if a.axes and axes_edits is None:
            p.error("--axes needs the perturbation axes: run python -m mjx_tasks.eval.carry check ... --axes ...")
        edits = scene.SceneEdits(**axes_edits(a.axes)) if a.axes else scene.DEFAULT_EDITS
        what = f"--suites {a.suites}" + (f" --axes {a.axes}" if a.axes else "") + (" --union" if a.union else "")
        try:
            print(f"carry check {what}: {check(a.suites.split(','), edits, a.union)}")
        except FileNotFoundError as e:
            raise SystemExit(f"carry check {what}: {str(e).splitlines()[0]}; carry the pack of `python -m "
                             f"mjx_tasks.eval.carry pack {what} --out ...`") from None
        return
    if a.cmd == "pack":
        edits, per_scene, extra = scene.DEFAULT_EDITS, None, []
        suites = a.suites.split(",")
        if a.protocol == "libero-plus":
            if a.axes or a.union:
                p.error("--protocol libero-plus takes its scenes' edits from the task table: drop --axes / --union")
            if reference_needs is None:
                p.error("--protocol libero-plus needs the reference table: run python -m mjx_tasks.eval.carry pack")
            try:
                fields, extra = reference_needs(suites, a.table)
            except (FileNotFoundError, ValueError) as e:
                raise SystemExit(f"error: {e}") from None
            per_scene = {sid: scene.SceneEdits(**f) for sid, f in fields.items()}
        elif a.table:
            p.error("--table belongs to --protocol libero-plus")
        if a.axes:
            if axes_edits is None:
                p.error("--axes needs the perturbation axes: run python -m mjx_tasks.eval.carry pack ... --axes ...")
            edits = scene.SceneEdits(**axes_edits(a.axes))
        sizes = pack(suites, a.out, edits, union=a.union, scene_edits=per_scene, extra=extra)
        for name, data in extra:
            print(f"{name}: {len(data) / 2**20:.1f} MiB")
        for sid, n in sizes.items():
            print(f"{sid}: bundle {n / 2**20:.1f} MiB")
        print(f"{a.out}: {a.out.stat().st_size / 2**20:.1f} MiB compressed")
    else:
        print(f"unpacked into {unpack(a.archive)}")


if __name__ == "__main__":
    main()
