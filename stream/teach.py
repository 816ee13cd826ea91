"""The served index's keeper: (re)loads it, adds recordings to it, prepares
the matcher on it, all off the poll loop.

``IndexKeeper.run(request)`` does one of the Daemon's queued requests
(``{"action": "reload"}`` or ``{"action": "add", "path", "label"}``) and
returns the ready index and its ``index_info``; the caller swaps it in with
``Daemon.swap_index``. stream/server.py calls it on a worker thread, so the
streams are served meanwhile on the old index. Requests run one at a time, in
order, each on the result of the previous one.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger("torquematch.daemon")


def index_info(index: Any, path: str | Path | None) -> dict:
    """What an ``index`` report says about the served index: path, SHA-256
    checksum (the file's, as stored in it; None for an unsaved index),
    motions, poses and labels."""
    meta = getattr(index, "metadata", None) or {}
    labels = sorted({str(m.get("label")) for m in index.motions if m.get("label") not in (None, "")})
    return {"path": None if path is None else str(path), "checksum": meta.get("checksum_sha256"),
            "motions": len(index.motions), "poses": int(index.n_poses), "labels": labels}  # fmt: skip


def factory_prepare(factory: Any) -> Callable[[Any, Any], Any]:
    """``(index, config) -> model`` as the daemon's matcher factory would
    prepare it (same kNN search), without touching the factory itself."""
    from .matcher import prepare

    search = getattr(factory, "search", None)

    def prepared(index: Any, config: Any) -> Any:
        model = prepare(index, config, search)
        warm = getattr(model.search, "warm", None)  # off the poll thread: not in the first frame after it
        if warm is not None:
            warm()
        return model

    return prepared


def _default_prepare(index: Any, matcher_config: Any) -> Any:
    from .matcher import prepare

    return prepare(index, matcher_config)


class IndexKeeper:
    """Loads, extends and prepares the index a daemon serves.

    path : the index file (reload re-reads it; a recording is added to the
        served index and the result saved there, atomically). None: an
        in-memory index, where reload keeps the current one and additions
        are not saved.
    index : the index served now (``latest`` is updated after every request)
    prepare : ``(index, matcher_config) -> model``, run on every new index
        before it is served (``stream.matcher.prepare``: the MatcherModel,
        patterns and calibration, handed to the daemon's matcher factory)
    """

    def __init__(self, path: str | Path | None, index: Any, matcher_config: Any = None,
                 prepare: Callable[[Any, Any], None] | None = None):  # fmt: skip
        self.path = None if path is None else Path(path)
        self.latest = index
        self.matcher_config = matcher_config
        self.prepare = prepare or _default_prepare
        self.model: Any = None  # the last prepared matcher model

    def info(self) -> dict:
        return index_info(self.latest, self.path)

    def run(self, request: dict) -> tuple[Any, dict]:
        """Do one request; returns (new index, its info + ``reason``, ``seconds``);
        the prepared matcher model is left in ``model``. Raises
        TorquematchError (user-facing) when it cannot; ``latest`` is then unchanged."""
        t0 = time.perf_counter()
        action = request.get("action")
        if action == "reload":
            index = self._load() if self.path is not None else self.latest
            reason = "reload"
        elif action == "add":
            index = self._add(request["path"], request.get("label"))
            reason = f"recorded {request.get('label')!r} from stream {request.get('stream')!r}"
        else:
            raise ValueError(f"unknown request {action!r}")
        self.model = self.prepare(index, self.matcher_config)
        self.latest = index
        info = {**index_info(index, self.path), "reason": reason, "seconds": round(time.perf_counter() - t0, 3)}
        if action == "add":
            info["added"] = str(request["path"])
        log.info(
            "index ready (%s): %d motions, %d poses in %.2f s", reason, info["motions"], info["poses"], info["seconds"]
        )
        return index, info

    def _load(self) -> Any:
        from ..index.store import load_index

        return load_index(self.path, expect_config=self.latest.config_dict)

    def _add(self, bvh_path: str, label: str | None) -> Any:
        from ..index.edit import add_files, with_matching
        from ..index.store import save_index

        index, _report = add_files(self.latest, [bvh_path], label=label)
        with_matching(index, self.latest)  # stored in the file, as build does
        if self.path is not None:
            save_index(index, self.path, build_info=index.metadata.get("build"))
        return index
