"""A one-entry memo keyed on a tensor's values: an Euler step of the whole-body shaper asks for one
configuration's kinematics and distances several times (its rows, the escape's Jacobian, the end-of-step
check, and the next step's rows at the state that check just evaluated)."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


class LastAnswer:
    """The last (key, answer) pair; ``get`` returns the answer again for an equal key (same dtype, shape, values)
    and an equal ``state`` (anything comparable with ==: e.g. the version counters of the tensors the answer
    was computed from, so that an obstacle moved in place is seen).

    The key is copied, so a caller that later changes its tensor in place does not change the memo.
    An answer made under ``torch.inference_mode`` is not handed out of it (autograd cannot save
    inference tensors), and none is kept for a key that requires grad (its graph belongs to that
    key: an equal new leaf must get its own). Callers must not write into an answer.
    """

    def __init__(self):
        self._key: Tensor | None = None
        self._state: Any = None
        self._answer: Any = None

    def get(self, key: Tensor, state: Any = None) -> Any:
        """The kept answer for ``key`` and ``state``, or None."""
        last = self._key
        if key.requires_grad:
            return None
        if (last is not None and last.dtype == key.dtype and last.shape == key.shape and state == self._state
                and torch.equal(last, key) and (torch.is_inference_mode_enabled() or not last.is_inference())):
            return self._answer
        return None

    def put(self, key: Tensor, answer: Any, state: Any = None) -> Any:
        """Keep ``answer`` for ``key`` and ``state`` (not for a key that requires grad), and return it."""
        if key.requires_grad:
            return answer
        self._key, self._state, self._answer = key.detach().clone(), state, answer
        return answer
