"""Tensor files as the public checkpoints ship them: sharded safetensors, one safetensors file, a ``.pth``.

A :class:`TensorFile` answers which keys a checkpoint holds and their shapes from the file headers
alone, and reads one tensor at a time, so a 5B checkpoint is checked without being loaded and
copied in without a second full copy in memory. Every problem with a file (a missing or corrupt
shard, an index naming a key its shard lacks) is a :class:`~wnm3d_cli.errors.UserError` of one line
naming the file; nothing here prints. :func:`write_sharded` writes the same layout back (shards +
``*.safetensors.index.json``), each file atomically. :class:`DerivedFile` shows a checkpoint in
another model's layout when its table is not one name for one name.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from ..errors import UserError
from ..io import atomic_path, atomic_write_text

INDEX_SUFFIX = ".safetensors.index.json"


class TensorFile:
    """Keys, shapes and tensors of one checkpoint; ``where(key)`` names the file that holds a key."""

    def __init__(self, path: Path, shapes: dict[str, tuple[int, ...]], files: dict[str, Path],
                 readers: dict[Path, object], raw: dict[str, torch.Tensor] | None = None) -> None:
        self.path = path
        self._shapes, self._files, self._readers, self._raw = shapes, files, readers, raw

    def keys(self) -> list[str]:
        return list(self._shapes)

    def shape(self, key: str) -> tuple[int, ...]:
        return self._shapes[key]

    def where(self, key: str) -> Path:
        return self._files.get(key, self.path)

    def tensor(self, key: str) -> torch.Tensor:
        """The tensor ``key`` on the CPU; a read failure (a file changed since it was opened) is one line."""
        if self._raw is not None:
            return self._raw[key]
        file = self._files[key]
        try:
            return self._readers[file].get_tensor(key)
        except Exception as exc:  # noqa: BLE001 - any reader failure is a bad file for the user
            raise UserError(f"{file}: cannot read tensor '{key}' ({_reason(exc)})") from None


def _reason(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _open_safetensors(path: Path) -> tuple[object, dict[str, tuple[int, ...]]]:
    """A lazy reader of one safetensors file and its header's shapes (a truncated or corrupt file is refused)."""
    if not path.is_file():
        raise UserError(f"{path}: file not found")
    try:
        reader = safe_open(str(path), framework="pt", device="cpu")
        shapes = {key: tuple(reader.get_slice(key).get_shape()) for key in reader.keys()}
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error type for every header problem
        raise UserError(f"{path}: not a readable safetensors file ({_reason(exc)})") from None
    return reader, shapes


def _open_index(index: Path) -> TensorFile:
    try:
        doc = json.loads(index.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{index}: not a readable index ({_reason(exc)})") from None
    weight_map = doc.get("weight_map") if isinstance(doc, dict) else None
    if not isinstance(weight_map, dict) or not weight_map:
        raise UserError(f"{index}: no 'weight_map' table of tensor -> shard")
    by_shard: dict[str, list[str]] = {}
    for key, shard in weight_map.items():
        by_shard.setdefault(str(shard), []).append(key)
    shapes, files, readers = {}, {}, {}
    for shard in sorted(by_shard):
        path = index.parent / shard
        if not path.is_file():
            raise UserError(f"{path}: shard named by {index.name} is missing")
        reader, shard_shapes = _open_safetensors(path)
        readers[path] = reader
        for key in by_shard[shard]:
            if key not in shard_shapes:
                raise UserError(f"{path}: lacks tensor '{key}' that {index.name} assigns to it")
            shapes[key], files[key] = shard_shapes[key], path
    return TensorFile(index, shapes, files, readers)


def _open_torch(path: Path) -> TensorFile:
    try:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError:  # mmap needs the zip format; legacy files load whole
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - truncated zips, pickles that are not weights, ...
        raise UserError(f"{path}: not a readable PyTorch state dict ({_reason(exc)})") from None
    if isinstance(state, dict) and not all(isinstance(v, torch.Tensor) for v in state.values()):
        state = state.get("state_dict", state.get("model", state))
    if not isinstance(state, dict) or not state or not all(
            isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise UserError(f"{path}: holds no state dict of named tensors")
    return TensorFile(path, {k: tuple(v.shape) for k, v in state.items()}, {}, {}, raw=state)


def pipeline_subfolder(path: str | Path, component: str) -> Path:
    """A diffusers pipeline folder (sub-folders, no weights of its own) means its ``component/``
    (``transformer``, ``vae``, ``text_encoder``, ``image_encoder``); anything else is read as given."""
    path = Path(path)
    if path.is_dir() and (path / component).is_dir() and not any(path.glob("*.safetensors*")):
        return path / component
    return path


def open_tensors(path: str | Path) -> TensorFile:
    """Open a checkpoint: a folder with one ``*.safetensors.index.json`` (or one ``*.safetensors``),
    an index file, a ``.safetensors`` file, or a ``.pth`` / ``.pt`` state dict (weights only)."""
    path = Path(path)
    if path.is_dir():
        indexes = sorted(path.glob(f"*{INDEX_SUFFIX}"))
        if len(indexes) > 1:
            raise UserError(f"{path}: holds {len(indexes)} safetensors indexes; name the one to read")
        if indexes:
            return _open_index(indexes[0])
        singles = sorted(path.glob("*.safetensors"))
        if len(singles) != 1:
            raise UserError(f"{path}: holds no safetensors index and {len(singles)} .safetensors files "
                            "(expected an index or exactly one file)")
        path = singles[0]
    if not path.exists():
        raise UserError(f"{path}: file not found")
    if path.name.endswith(INDEX_SUFFIX):
        return _open_index(path)
    if path.suffix == ".safetensors":
        reader, shapes = _open_safetensors(path)
        return TensorFile(path, shapes, {k: path for k in shapes}, {path: reader})
    if path.suffix in (".pth", ".pt"):
        return _open_torch(path)
    raise UserError(f"{path}: not a weights file (expected a folder, .safetensors, {INDEX_SUFFIX}, .pth or .pt)")


def write_sharded(tensors: dict[str, torch.Tensor], folder: str | Path, name: str = "diffusion_pytorch_model",
                  max_shard_bytes: int = 5 * 2**30) -> Path:
    """Write ``tensors`` as ``{name}-0000i-of-0000n.safetensors`` shards and ``{name}.safetensors.index.json``.

    Tensors go to shards in key order, a new shard starting when the next would pass
    ``max_shard_bytes``. Returns the index path. Each file is written atomically.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    groups: list[list[str]] = [[]]
    size = 0
    for key in sorted(tensors):
        nbytes = tensors[key].numel() * tensors[key].element_size()
        if groups[-1] and size + nbytes > max_shard_bytes:
            groups.append([])
            size = 0
        groups[-1].append(key)
        size += nbytes
    weight_map = {}
    for i, keys in enumerate(groups, start=1):
        shard = f"{name}-{i:05d}-of-{len(groups):05d}.safetensors"
        with atomic_path(folder / shard) as tmp:
            save_file({k: tensors[k].detach().contiguous().cpu() for k in keys}, str(tmp))
        weight_map.update({k: shard for k in keys})
    total = sum(t.numel() * t.element_size() for t in tensors.values())
    index = folder / f"{name}{INDEX_SUFFIX}"
    atomic_write_text(index, json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map},
                                        indent=2, sort_keys=True) + "\n")
    return index


# one stored tensor -> [(module key, its shape, how the stored tensor becomes it)]
Derive = Callable[[str, tuple[int, ...]], list[tuple[str, tuple[int, ...], Callable[[torch.Tensor], torch.Tensor]]]]


class DerivedFile(TensorFile):
    """A checkpoint seen in a module's layout where a stored tensor may become several, or change shape.

    Fused q/k/v projections split in three, one embedding filling two tied entries, a class token
    stored as [1, 1, D] for a [D] parameter: ``derive`` plans each from the stored key and header
    shape alone, so checking names and shapes (a meta-device module) still reads no tensor, and a
    tensor is transformed only when it is copied. A stored key ``derive`` maps to nothing is not shown.
    """

    def __init__(self, base: TensorFile, derive: Derive) -> None:
        plan: dict[str, tuple[str, Callable[[torch.Tensor], torch.Tensor]]] = {}
        shapes: dict[str, tuple[int, ...]] = {}
        for key in base.keys():
            for new, shape, fn in derive(key, base.shape(key)):
                if new in plan:
                    raise UserError(f"{base.where(key)}: tensors '{plan[new][0]}' and '{key}' both map to '{new}'")
                plan[new], shapes[new] = (key, fn), tuple(shape)
        super().__init__(base.path, shapes, {k: base.where(src) for k, (src, _) in plan.items()}, {})
        self.base, self._plan = base, plan

    def tensor(self, key: str) -> torch.Tensor:
        source, fn = self._plan[key]
        return fn(self.base.tensor(source))
