"""The training guard: a run whose loss or weights become NaN/inf stops with a clear message.

What stops a run (:class:`ggsd.errors.TrainingError`, so ``ggsd train`` exits non-zero):

* without AMP, a step whose loss is NaN/inf (the message names the epoch, the step and the
  scenes of the batch);
* with AMP, :data:`MAX_CONSECUTIVE_SKIPPED` steps in a row that ``GradScaler`` skipped (it
  found inf/NaN gradients) or whose loss was not finite. Single skipped steps are AMP's normal
  calibration of its loss scale: they are counted (``amp_skipped_steps`` in the epoch metrics)
  and the run goes on;
* weights that are not finite when a checkpoint is written
  (:func:`ggsd.train.checkpoint.save_checkpoint` refuses them, so the last good checkpoint is
  kept).

Cost: the loss is read back once per step (the loop reads it for the metrics anyway), and
``GradScaler.get_scale`` once per AMP step; the weights are checked once per epoch, never per
step (a non-finite weight shows in the next step's loss).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ggsd.errors import TrainingError

#: AMP steps skipped in a row that end a run. GradScaler halves its scale (2^16 at the start)
#: on every skip, so 20 skips in a row take it 2^20 below where it was: the gradients overflow
#: float16 even unscaled, which is divergence, not calibration (that takes a few skips).
MAX_CONSECUTIVE_SKIPPED = 20


def _scenes(names: Sequence[str]) -> str:
    shown = ", ".join(names[:8])
    return shown + (f" and {len(names) - 8} more" if len(names) > 8 else "")


class StepGuard:
    """Checks every step of one epoch.

    Args:
        epoch: the 1-based epoch number (for messages).
        amp: whether the steps run through a ``GradScaler``.
        max_skipped: consecutive skipped AMP steps that stop the run.

    Attributes:
        step: 1-based number of the step being checked.
        skipped: AMP steps skipped in this epoch (scaler skips and non-finite losses).
    """

    def __init__(
        self, epoch: int, *, amp: bool, max_skipped: int = MAX_CONSECUTIVE_SKIPPED
    ) -> None:
        if max_skipped < 1:
            raise ValueError(f"max_skipped must be >= 1, got {max_skipped}")
        self.epoch = epoch
        self.amp = amp
        self.max_skipped = max_skipped
        self.step = 0
        self.skipped = 0
        self._in_a_row = 0
        self._loss_finite = True

    def check_loss(self, loss: torch.Tensor, names: Sequence[str]) -> float:
        """The step's loss as a float; raises unless it is finite or AMP may skip the step.

        Raises:
            TrainingError: not finite, without AMP.
        """
        self.step += 1
        value = float(loss.detach())
        self._loss_finite = math.isfinite(value)
        if not self._loss_finite and not self.amp:
            raise TrainingError(
                f"training diverged: the loss is {value} at epoch {self.epoch}, step "
                f"{self.step} (scenes {_scenes(names)}); the last checkpoint is kept. Lower "
                "train.lr or check these scenes' files"
            )
        return value

    def check_amp_step(
        self, scale_before: float, scale_after: float, names: Sequence[str] = ()
    ) -> bool:
        """Records an AMP step from ``GradScaler.get_scale()`` before and after ``update()``.

        Returns:
            True when the optimiser step was applied (the scale did not drop and the loss was
            finite).

        Raises:
            TrainingError: :attr:`max_skipped` bad steps in a row.
        """
        applied = scale_after >= scale_before and self._loss_finite
        if applied:
            self._in_a_row = 0
            return True
        self.skipped += 1
        self._in_a_row += 1
        if self._in_a_row >= self.max_skipped:
            raise TrainingError(
                f"training diverged: {self._in_a_row} mixed-precision steps in a row had "
                f"inf/NaN gradients or loss (epoch {self.epoch}, steps "
                f"{self.step - self._in_a_row + 1}..{self.step}, last scenes {_scenes(names)}; "
                f"loss scale now {scale_after:g}); the last checkpoint is kept. Lower train.lr, "
                "check the data, or set train.amp=false to see the failing step"
            )
        return False

    def counts(self) -> bool:
        """Whether the current step's loss enters the epoch's mean (it is finite)."""
        return self._loss_finite
