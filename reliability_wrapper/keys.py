"""One spelling for every score: the key scheme shared by logs, SB3 ``info``, TorchRL and MLflow.

Two kinds of score, each per tap (``"input"``, ``"features"`` or a layer's name, and
``"both"``, the mean over taps):

- ``"reliability"``: higher = more trustworthy, in ``[0, 1]``;
- ``"rnd"``: RND's uncertainty, higher = less known, unbounded.

Flat stores (logs, MLflow metrics, SB3 ``info``) use ``"<kind>/<tap>"``; TensorDicts use the
nested key ``(<kind>, <tap>)``. Training terms (``"loss"``, and for reliability ``"improve"``,
``"forget"``, ``"regularizer"``: :data:`TERMS`) are ``"<term>/<kind>/<tap>"`` and
``(<term>, <kind>, <tap>)``: a flat key is always the nested key joined with ``"/"``.
"""

from __future__ import annotations

RELIABILITY = "reliability"
RND = "rnd"
BOTH = "both"
INPUT = "input"
FEATURES = "features"
LOSS = "loss"
KINDS = (RELIABILITY, RND)
#: the training terms an update reports: RND has ``"loss"`` only, reliability all four (Eqs. 15-18)
TERMS = (LOSS, "improve", "forget", "regularizer")


def flat_key(kind: str, tap: str) -> str:
    """``"<kind>/<tap>"``, the key in logs, MLflow and SB3 ``info``.

    :param kind: ``"reliability"`` or ``"rnd"``.
    :param tap: the tap's name.
    :return: the flat key.
    """
    return f"{kind}/{tap}"


def nested_key(kind: str, tap: str) -> tuple[str, str]:
    """``(<kind>, <tap>)``, the key in a TensorDict.

    :param kind: ``"reliability"`` or ``"rnd"``.
    :param tap: the tap's name.
    :return: the nested key.
    """
    return (kind, tap)


def term_key(term: str, kind: str, tap: str) -> str:
    """``"<term>/<kind>/<tap>"``, the key of a training term (``"loss"``, ``"forget"``, ...) in logs.

    :param term: the loss term's name.
    :param kind: ``"reliability"`` or ``"rnd"``.
    :param tap: the tap's name.
    :return: the flat key.
    """
    return f"{term}/{kind}/{tap}"


def batch_scores(logs: dict) -> dict:
    """The trained batch's mean scores, from one update's training terms (``"<term>/<kind>/<tap>"``).

    ``"reliability/<tap>"`` is ``-improve`` (the batch's mean reliability before the step, without
    the far-state factor scoring applies) and ``"rnd/<tap>"`` RND's loss (its mean uncertainty on
    the batch), for every tap in ``logs``. The SB3 callback and the TorchRL loss log them beside the terms.

    :param logs: what :meth:`~reliability_wrapper.ReliabilityMonitor.update` returns.
    :return: ``{"<kind>/<tap>": value}``.
    """
    out = {}
    for key, value in logs.items():
        parts = key.split("/")
        if len(parts) == 3 and parts[:2] == ["improve", RELIABILITY]:
            out[flat_key(RELIABILITY, parts[2])] = -value
        elif len(parts) == 3 and parts[:2] == [LOSS, RND]:
            out[flat_key(RND, parts[2])] = value
    return out


def flatten(nested: dict) -> dict:
    """``{kind: {tap: v}}`` (SB3 ``info``, a TensorDict's nested keys) to ``{"<kind>/<tap>": v}``.

    :param nested: scores keyed by kind, then by tap (deeper levels are joined too).
    :return: the same values under flat keys.
    """
    out = {}
    for key, value in nested.items():
        if isinstance(value, dict):
            out.update({f"{key}/{k}": v for k, v in flatten(value).items()})
        else:
            out[key] = value
    return out
