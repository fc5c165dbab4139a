"""The memo the runner hands stages (``Inputs.memo``, see :class:`~capture_pipeline.engine.stage.Memo`).

:class:`StoreMemo` keeps memoised bytes in the store as memo artifacts
(:mod:`capture_pipeline.store.memo`): a per-key lock (local stores) makes concurrent
tasks build each key once, and each instance (one per task) remembers what it has looked
up.  (Inputs built by hand get ``stage.LocalMemo``, which keeps them in memory: the stage
contract itself imports nothing from the store.)
"""

from __future__ import annotations

import threading
from typing import Callable

from capture_pipeline.engine.stage import Memoised
from capture_pipeline.store import Store
from capture_pipeline.store.locks import hold
from capture_pipeline.store.memo import MemoRecord, lookup_memo, memo_action_key, put_memo


class StoreMemo:
    """Memoised bytes kept in ``store`` (implements ``stage.Memo``)."""

    def __init__(self, store: Store):
        self._store = store
        self._seen: dict[str, Memoised] = {}
        self._lock = threading.Lock()

    def _view(self, rec: MemoRecord) -> Memoised:
        st, digest = self._store, rec.digest
        return Memoised(rec.key, digest, rec.size, st.blob_path(digest), lambda: st.get_blob(digest))

    def lookup(self, key: str) -> Memoised | None:
        m = self._seen.get(key)
        if m is None:
            rec = lookup_memo(self._store, key)
            if rec is None:
                return None
            m = self._seen[key] = self._view(rec)
        return m

    def get(self, key: str, build: Callable[[], bytes], *, schema: str, name: str,
            attrs: dict | None = None, media_type: str = "") -> Memoised:
        m = self.lookup(key)
        if m is not None:
            return m
        with self._lock, hold(self._store, memo_action_key(key), what=f"memo {name}"):
            rec = lookup_memo(self._store, key)  # another task may have built it meanwhile
            if rec is None:
                rec = put_memo(self._store, key, build(), schema=schema, name=name, attrs=attrs,
                               media_type=media_type)
        m = self._seen[key] = self._view(rec)
        return m
