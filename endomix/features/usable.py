"""Whether weight files found by :mod:`endomix.weights` load into their matchers' models (`endomix
doctor`). It is here, not in ``endomix.weights``, because the models import that module."""

from __future__ import annotations

from endomix.weights import Resolved, load_torch_file


def unusable(r: Resolved) -> str | None:
    """Why ``r``'s files are not usable weights of their matcher, or None when they are: each file is read
    with ``weights_only=True`` (pickled code is refused, never run) and loaded into the matcher's model,
    as a build would."""
    from endomix.errors import EndomixError

    try:
        for f in r.files.values():
            load_torch_file(f)
        if r.matcher == "loftr":
            from endomix.features.loftr import load_loftr

            load_loftr(str(r.files["model"]), download=False)
        else:
            from endomix.features.lightglue import load_extractor, load_lightglue

            load_extractor(r.matcher.split("-")[0], r.files["extractor"])
            load_lightglue(r.files["lightglue"])
    except EndomixError as exc:
        return str(exc)
    return None
