"""The episode cache of a table or a sweep: one gzip-compressed JSON-lines file.

A cache named `DIR/episodes` is the file `DIR/episodes.jsonl.gz` (the name a table's command
gives with `--cache`, or a sweep's `OUT/episodes`). Each line is one episode's record: the job's
name (`greedy/temporal-n10-s2000`), its `episode_key`, the `code_version` that played it, the
`identity` the key hashes, and the payload the job returned (policy, seed, metrics, command, …).

What an episode *is* (`identity`): the policy resolved to its parameters — the registry entry,
its options with the preset merged in, and the sha256 of every file it loads (a checkpoint's
manifest and weights, the distilled default's) — and the scenario, N, seed and engine. A bare
`distilled` whose manifest changed resolves to another identity, so its old episodes are not
its episodes any more: they are played again. Paths are not part of it, only file contents,
so a checkpoint found under another folder (a Ray worker's absolute path) is the same policy.

What played it (`code_version`, `CODE_VERSION`): `RESULTS_VERSION`, a number bumped by hand
whenever the simulator, a scenario generator, a metric or a shipped policy's code changes what
an episode gives, and the package version. An episode of another code version is *stale*:
`require_fresh` refuses it with an error naming the versions unless the caller allows it (the
commands' `--allow-stale`), and a table built from it says which versions it holds. Episodes
migrated from the per-episode JSON files of before (`experiments/migrate_episode_cache.py`)
carry the code version `legacy` and the commit they were played at.

While a sweep runs, each finished episode is appended to a journal beside the file
(`DIR/episodes.journal.jsonl`, one line flushed per episode, so a killed sweep loses at most
the line being written); `flush` folds the journal into the compressed file and removes it,
and opening a cache folds in a journal a killed sweep left. The compressed file is
deterministic: records sorted by name, keys sorted, gzip's timestamp 0, so the same episodes
give the same bytes.
"""

from __future__ import annotations

import dataclasses
import functools
import gzip
import hashlib
import importlib.metadata
import io
import json
import logging
import os
from collections import Counter
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Final, Protocol

from policies.registry import PRETRAINED_POLICY, REGISTRY, UnknownPolicyError, parse_spec
from policies.sim.metrics import EpisodeMetrics

log = logging.getLogger(__name__)

# Bump when the simulator, a scenario generator, a metric or a shipped policy's code changes
# what an episode gives: every cached episode then reads as stale until replayed.
RESULTS_VERSION: Final = 1
LEGACY: Final = "legacy"
SUFFIX: Final = ".jsonl.gz"
JOURNAL_SUFFIX: Final = ".journal.jsonl"
# The files a checkpoint directory loads (its evaluations and training curves are not read).
WEIGHT_SUFFIXES: Final = (".safetensors", ".npz", ".pt", ".pth")
# The files a registry entry loads when no option names others.
_DISTILLED_DEFAULT = PRETRAINED_POLICY.parent / "distilled"
DEFAULT_FILES: Final[Mapping[str, tuple[str, Path]]] = {
    "distilled": ("checkpoint", _DISTILLED_DEFAULT),
    "greedy+micro": ("checkpoint", PRETRAINED_POLICY),
}


def _package_version() -> str:
    try:
        return importlib.metadata.version("uavsched")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


CODE_VERSION: Final = f"results-{RESULTS_VERSION} uavsched-{_package_version()}"


class StaleCacheError(ValueError):
    """Cached episodes played by another code version, used only when asked for."""


class CachedJob(Protocol):
    """What the cache needs of a job: its name and what it plays."""

    @property
    def key(self) -> str: ...

    def identity(self) -> dict[str, Any]: ...


# ---- identity ---------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4096)
def _sha256(path: Path, mtime_ns: int, size: int) -> str:
    del mtime_ns, size  # part of the cache key only: a rewritten file is hashed again
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def file_sha256(path: Path) -> str:
    stat = path.stat()
    return _sha256(path.resolve(), stat.st_mtime_ns, stat.st_size)


def checkpoint_files(path: Path) -> dict[str, str]:
    """{file name: sha256} of what a checkpoint loads (its manifest and weights); {} when absent."""
    folder = path.parent if path.name == "manifest.json" else path
    if folder.is_file():
        return {folder.name: file_sha256(folder)}
    if not folder.is_dir():
        return {}
    return {
        p.name: file_sha256(p)
        for p in sorted(folder.iterdir())
        if p.is_file() and (p.name == "manifest.json" or p.suffix in WEIGHT_SUFFIXES)
    }


def _option_files(value: str) -> dict[str, str] | None:
    """The files an option's value names: a registry checkpoint (`pretrained`) or a path."""
    entry = REGISTRY.get(value)
    if entry is not None and entry.checkpoint is not None:
        return checkpoint_files(entry.checkpoint)
    if value and "/" in value and Path(value).exists():
        return checkpoint_files(Path(value))
    return None


def resolve_policy(spec: str) -> dict[str, Any]:
    """A policy spec resolved to what it plays: entry, options (preset included) and the
    sha256 of the files it loads. Nothing is imported or loaded."""
    try:
        parsed = parse_spec(spec)
    except (UnknownPolicyError, ValueError):
        return {"unresolved": spec}
    if parsed.path is not None:
        return {"name": None, "options": {}, "files": {"checkpoint": checkpoint_files(parsed.path)}}
    assert parsed.name is not None  # parse_spec gives a name or a path
    entry = REGISTRY[parsed.name]
    options = {**entry.preset, **parsed.options}
    files: dict[str, dict[str, str]] = {}
    if entry.checkpoint is not None:
        files["checkpoint"] = checkpoint_files(entry.checkpoint)
    default = DEFAULT_FILES.get(entry.name)
    if default is not None and default[0] not in options:
        files[default[0]] = checkpoint_files(default[1])
    shown: dict[str, str] = {}
    for key, value in sorted(options.items()):
        named = _option_files(value)
        if named is None:
            shown[key] = value
        else:  # by content, not by where it lies
            shown[key] = "@files"
            files[key] = named
    return {"name": entry.name, "options": shown, "files": files}


def episode_key(identity: Mapping[str, Any]) -> str:
    text = json.dumps(identity, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:24]


def stamp(job: CachedJob, payload: Mapping[str, Any], version: str = CODE_VERSION) -> dict[str, Any]:
    """The record of `job` played by `version`: its payload, name, identity and key."""
    identity = job.identity()
    return {
        **payload,
        "name": job.key,
        "identity": identity,
        "episode_key": episode_key(identity),
        "code_version": version,
    }


def metrics_of(record: Mapping[str, Any]) -> EpisodeMetrics | None:
    """A record's metrics (fields this code does not know are dropped); None when unreadable."""
    try:
        known = {f.name for f in dataclasses.fields(EpisodeMetrics)}
        return EpisodeMetrics(**{k: v for k, v in record["metrics"].items() if k in known})
    except (KeyError, TypeError, AttributeError, ValueError):
        return None


# ---- the file -----------------------------------------------------------------------------------


def cache_file(cache: Path) -> Path:
    """`DIR/episodes` -> `DIR/episodes.jsonl.gz` (a path already ending so is kept)."""
    return cache if cache.name.endswith(SUFFIX) else cache.with_name(cache.name + SUFFIX)


def _line(record: Mapping[str, Any]) -> str:
    return json.dumps(record, sort_keys=True, separators=(",", ":"))


def write_records(path: Path, records: Iterable[Mapping[str, Any]]) -> None:
    """Records sorted by name, one JSON line each, gzip with timestamp 0: same records, same bytes."""
    ordered = sorted(records, key=lambda r: str(r["name"]))
    buffer = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buffer, mtime=0, compresslevel=9) as gz:
        for record in ordered:
            gz.write((_line(record) + "\n").encode("utf-8"))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buffer.getvalue())
    os.replace(tmp, path)  # whole or absent, even if killed


def _read_lines(lines: Iterable[str], where: Path) -> Iterable[dict[str, Any]]:
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except ValueError:  # the line a killed sweep was writing
            log.warning("%s line %d: not a whole record, ignored", where, number)
            continue
        if isinstance(record, dict) and isinstance(record.get("name"), str):
            yield record


class EpisodeCache:
    """The records of one cache (`DIR/episodes`: `DIR/episodes.jsonl.gz` and its journal)."""

    def __init__(self, cache: Path) -> None:
        self.path = cache_file(cache)
        self.journal = self.path.with_name(self.path.name.removesuffix(SUFFIX) + JOURNAL_SUFFIX)
        self.records: dict[str, dict[str, Any]] = self._on_disk()
        # What this process wrote and dropped: `flush` lays them over what another process
        # sharing the cache may have written since (the file and the journal as they are then).
        self._touched: set[str] = set()
        self._dropped: set[str] = set()
        if self.journal.is_file():  # a sweep killed before it flushed
            self.flush()

    def _on_disk(self) -> dict[str, dict[str, Any]]:
        """The records of the file and its journal as they are now."""
        records: dict[str, dict[str, Any]] = {}
        if self.path.is_file():
            with gzip.open(self.path, "rt", encoding="utf-8") as f:
                records.update((r["name"], r) for r in _read_lines(f, self.path))
        if self.journal.is_file():
            text = self.journal.read_text(encoding="utf-8").splitlines()
            records.update((r["name"], r) for r in _read_lines(text, self.journal))
        return records

    def __len__(self) -> int:
        return len(self.records)

    def find(self, job: CachedJob) -> dict[str, Any] | None:
        """The record of exactly this job (same name and identity), whatever code version played it."""
        record = self.records.get(job.key)
        if record is None or record.get("episode_key") != episode_key(job.identity()):
            return None
        return record

    def metrics(self, job: CachedJob) -> EpisodeMetrics | None:
        record = self.find(job)
        return None if record is None else metrics_of(record)

    def put(self, record: dict[str, Any]) -> None:
        """Add (or replace) a record; it is in the journal at once, in the file at `flush`."""
        self.records[record["name"]] = record
        self._touched.add(record["name"])
        self._dropped.discard(record["name"])
        self.journal.parent.mkdir(parents=True, exist_ok=True)
        with self.journal.open("a", encoding="utf-8") as f:
            f.write(_line(record) + "\n")
            f.flush()

    def drop(self, names: Iterable[str]) -> int:
        gone = [n for n in names if self.records.pop(n, None) is not None]
        self._dropped.update(gone)
        self._touched.difference_update(gone)
        if gone:
            self.flush()
        return len(gone)

    def flush(self) -> None:
        """Write the records and remove the journal. What another process sharing the cache
        wrote since this one opened it (the file, its journal lines) is kept, under what this
        one wrote or dropped: two sweeps on one cache lose nothing of each other's."""
        merged = {**self.records, **self._on_disk()}
        merged.update((name, self.records[name]) for name in self._touched)
        for name in self._dropped:
            merged.pop(name, None)
        self.records = merged
        if self.records or self.path.is_file():
            write_records(self.path, self.records.values())
        self.journal.unlink(missing_ok=True)

    def versions(self, jobs: Iterable[CachedJob]) -> Counter[str]:
        """How many of these jobs' records each code version played."""
        return Counter(str(r.get("code_version")) for j in jobs if (r := self.find(j)) is not None)


def version_text(versions: Mapping[str, int]) -> str:
    return ", ".join(f"{v} ({k} episodes)" for v, k in sorted(versions.items()))


def require_fresh(cache: EpisodeCache, jobs: Iterable[CachedJob], allow_stale: bool) -> Counter[str]:
    """The code versions of these jobs' cached episodes; raises `StaleCacheError` when some are
    not this code's and `allow_stale` is False."""
    versions = cache.versions(jobs)
    stale = {v: k for v, k in versions.items() if v != CODE_VERSION}
    if stale and not allow_stale:
        raise StaleCacheError(
            f"{cache.path}: {sum(stale.values())} cached episodes were played by another code version "
            f"({version_text(stale)}; this code is {CODE_VERSION}). Pass --allow-stale to use them "
            "(the table then says which versions it holds), or remove them to play them again."
        )
    return versions
