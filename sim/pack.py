"""A results folder packed to travel back from a machine that returns only a few files of limited
size (the GPU device machine: at most 8 files of 16 MiB), and unpacked again.

    python -m sim.pack results/study --out $OUT            # study.zip, or study.zip.part01 ...
    python -m sim.pack --unpack FILES_AT/study.zip* --to results/study

Packed: everything of the folder except training checkpoints (`checkpoints/`: ≈ 4 MB a saved step
of the state-only model, 1.4 MB of params and twice that of Adam state, 2-3 steps kept per run, so
≈ 0.5 GB for a 48-run study):
results.md, success.*, figures, rollouts/*.npz, experiment.json, every run's config.json,
metrics.jsonl, best.json and loss.png. sim.experiment continues from such a folder without the
checkpoints (rollouts record what they evaluated). One zip, cut into parts of `--max-mib` when
larger; the parts joined in name order are the zip again.
"""

from __future__ import annotations

import dataclasses
import io
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import tyro

from actjax.cli import UserError, entry_point

SKIPPED_FOLDERS = ("checkpoints",)
MAX_PARTS = 7  # the device machine returns 8 files: one is left for the log


class PackError(UserError, ValueError):
    """A folder that cannot be packed within the limits, or parts that do not make a zip."""


def packed_files(folder: Path) -> list[Path]:
    """The files of `folder` that travel (relative paths, sorted)."""
    return sorted(p.relative_to(folder) for p in folder.rglob("*")
                  if p.is_file() and not set(SKIPPED_FOLDERS) & set(p.relative_to(folder).parts))


def pack(folder: Path, dest: Path, max_mib: float = 15.0, name: str | None = None,
         max_parts: int = MAX_PARTS) -> list[Path]:
    """Zip `folder` (less checkpoints) into `dest`: <name>.zip, or <name>.zip.partNN of at most
    `max_mib` MiB each when larger, at most `max_parts` of them. Returns the files written."""
    folder, dest = Path(folder), Path(dest)
    if not folder.is_dir():
        raise PackError(f"{folder} is not a folder; pass the results folder of sim.experiment --out")
    name = name or folder.name.lstrip(".")  # .jax_cache -> jax_cache.zip (returned: no dot files)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for rel in packed_files(folder):
            z.write(folder / rel, Path(folder.name) / rel)
    data = buf.getvalue()
    limit = int(max_mib * 2**20)
    parts = [data[i:i + limit] for i in range(0, len(data), limit)] or [data]
    if len(parts) > max_parts:
        sizes = sorted(((f.stat().st_size, rel) for rel in packed_files(folder)
                        for f in [folder / rel]), reverse=True)[:5]
        raise PackError(f"{folder} packs into {len(data) / 2**20:.0f} MiB, more than {max_parts} "
                        f"parts of {max_mib:g} MiB; the largest files: "
                        + ", ".join(f"{rel} ({size / 2**20:.1f} MiB)" for size, rel in sizes)
                        + ". Bring back fewer tasks per call (fewer --tasks / --sweep values)")
    dest.mkdir(parents=True, exist_ok=True)
    if len(parts) == 1:
        targets = [dest / f"{name}.zip"]
    else:
        targets = [dest / f"{name}.zip.part{i + 1:02d}" for i in range(len(parts))]
    for path, part in zip(targets, parts, strict=True):
        path.write_bytes(part)
    return targets


def unpack(sources: Sequence[Path], to: Path) -> Path:
    """Join the pack's parts (files, or the folder holding them) and extract its folder's contents
    into `to` (created; files of the same names are replaced, others kept)."""
    files: list[Path] = []
    for src in map(Path, sources):
        if src.is_dir():
            files += sorted(p for p in src.iterdir() if ".zip" in p.name)
        elif src.is_file():
            files.append(src)
        else:
            raise PackError(f"{src} does not exist; pass the files sim.pack wrote (or their folder)")
    if not files:
        raise PackError(f"no .zip or .zip.partNN files in {', '.join(map(str, sources))}")
    packs = sorted({p.name.split(".zip")[0] for p in files})
    if len(packs) > 1:
        raise PackError(f"{', '.join(map(str, sources))} hold several packs ({', '.join(packs)}); "
                        f"pass the files of one, e.g. {packs[0]}.zip*")
    try:
        z = zipfile.ZipFile(io.BytesIO(b"".join(p.read_bytes() for p in sorted(files))))
    except zipfile.BadZipFile:
        raise PackError(f"{', '.join(p.name for p in files)} do not join into a zip: pass every "
                        "part of one pack") from None
    to = Path(to)
    with z:
        for info in z.infolist():
            rel = Path(*Path(info.filename).parts[1:])  # without the packed folder's own name
            if info.is_dir() or not rel.parts or ".." in rel.parts:
                continue
            target = to / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(z.read(info))
    return to


@dataclasses.dataclass
class Args:
    """Pack a results folder for the trip back from the GPU machine, or unpack it here."""

    sources: Annotated[tuple[Path, ...], tyro.conf.Positional]
    """To pack: the results folder. With --unpack: the pack's files or the folder holding them."""
    out: Path | None = None
    """Where the pack's files go (packing)."""
    unpack: bool = False
    to: Path | None = None
    """The results folder to unpack into (with --unpack)."""
    max_mib: float = 15.0
    max_parts: int = MAX_PARTS


def main(argv: Sequence[str] | None = None) -> list[Path]:
    args = tyro.cli(Args, args=argv, prog="python -m sim.pack")
    if args.unpack:
        if args.to is None:
            raise PackError("--unpack needs --to RESULTS_FOLDER")
        print(unpack(args.sources, args.to))
        return [args.to]
    if len(args.sources) != 1 or args.out is None:
        raise PackError("pass one results folder and --out DEST (or --unpack FILES --to FOLDER)")
    written = pack(args.sources[0], args.out, args.max_mib, max_parts=args.max_parts)
    for path in written:
        print(f"{path} ({path.stat().st_size / 2**20:.1f} MiB)")
    return written


if __name__ == "__main__":
    entry_point(main, compile_cache=False)  # no jax here
