"""Result files that only a run of this database can have written.

A finished run's result file waits in the checkpoint folder until the driver has committed it
(so that a driver killed in between loses nothing), and a checkpoint folder may be shared. A
file planted there must not become a result. Each database holds a secret (the ``keys`` table,
made with its schema); a run's key is derived from it, the run's id and its config hash
(:func:`result_key`); the worker that trains the run gets that key on its standard input, never in
a file, and seals the result with it, naming the claim (``attempt``) it trained under
(:func:`seal`). The driver accepts a result file only with a seal of that run's key
(:func:`is_sealed`): a file from another database, another run or config, a hand-edited median,
or one written without the key is refused. A seal from an earlier attempt of the same run is
accepted: the driver that claimed it may have died before committing, and results are
deterministic. Whoever can read the database can read its secret: the database is the thing
to keep private, not the checkpoint folder.
"""

from __future__ import annotations

import hashlib
import hmac
import json
from typing import Any

__all__ = ["is_sealed", "result_key", "seal"]


def result_key(secret: str, run_id: int, config_hash: str) -> str:
    """The key of run ``run_id`` with ``config_hash`` of the database whose secret this is."""
    message = f"tdterm result of run {int(run_id)} with config {config_hash}".encode()
    return hmac.new(bytes.fromhex(secret), message, hashlib.sha256).hexdigest()


def _mac(plain: dict, key: str) -> str:
    text = json.dumps(plain, sort_keys=True, separators=(",", ":")).encode()
    return hmac.new(bytes.fromhex(key), text, hashlib.sha256).hexdigest()


def seal(result: dict, key: str, attempt: str) -> dict:
    """``result`` as JSON can hold it, with the claim it was trained under and its seal."""
    plain = json.loads(json.dumps({**result, "attempt": attempt}))  # what a reader will see
    plain.pop("seal", None)
    return {**plain, "seal": _mac(plain, key)}


def is_sealed(result: Any, key: str) -> bool:
    """Whether ``result`` (read from JSON) carries the seal of ``key`` over all of itself."""
    if not isinstance(result, dict) or not isinstance(result.get("seal"), str):
        return False
    plain = {k: v for k, v in result.items() if k != "seal"}
    try:
        return hmac.compare_digest(_mac(plain, key), result["seal"])
    except (TypeError, ValueError):
        return False
