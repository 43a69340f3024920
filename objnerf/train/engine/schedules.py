"""The training schedules: the batch size (Instant-NGP's samples per step), the field's learning
rate, and the marching step over training."""

from __future__ import annotations

from collections.abc import Sequence

BATCH_GRANULARITY = 256  # Instant-NGP rounds its adaptive ray count up to a multiple of this


def next_ray_count(rays: int, target_samples: int, measured_samples: int, max_rays: int) -> int:
    """Instant-NGP's batch rule: scale the ray count by ``target / measured`` samples, round it
    up to a multiple of 256, and cap it at ``max_rays``
    (``rays <- min(next_multiple(rays * target / measured, 256), max)``).

    >>> next_ray_count(4096, 262144, 65536, 262144)  # 16 samples a ray: 16384 rays carry 2^18
    16384
    >>> next_ray_count(4096, 262144, 0, 262144)  # nothing was sampled: the largest batch
    262144
    """
    if measured_samples <= 0:
        return max_rays
    wanted = int(rays * target_samples / measured_samples)
    rounded = -(-max(wanted, 1) // BATCH_GRANULARITY) * BATCH_GRANULARITY
    return min(rounded, max_rays)


def field_learning_rate(step: int, steps: int, lr: float, end_fraction: float, start_factor: float = 1.0,
                        start_steps: int = 0) -> float:
    """The field's learning rate at ``step``: exponential decay from ``lr`` to
    ``end_fraction * lr`` over the schedule's ``steps``, times a start factor that falls
    exponentially from ``start_factor`` to 1 over the first ``start_steps`` steps:

        lr_k = lr * end_fraction^(k / steps) * start_factor^max(0, 1 - k / start_steps)

    >>> field_learning_rate(0, 2000, 0.01, 0.1)  # the schedule alone starts at lr ...
    0.01
    >>> round(field_learning_rate(2000, 2000, 0.01, 0.1), 6)  # ... and ends at a tenth of it
    0.001
    >>> round(field_learning_rate(0, 2000, 0.01, 0.1, 4.0, 200), 6)  # the first step at 4 lr
    0.04
    >>> round(field_learning_rate(100, 2000, 0.01, 0.1, 4.0, 200) / field_learning_rate(100, 2000, 0.01, 0.1), 6)
    2.0
    >>> field_learning_rate(200, 2000, 0.01, 0.1, 4.0, 200) == field_learning_rate(200, 2000, 0.01, 0.1)
    True
    """
    rate = lr * end_fraction ** (step / max(1, steps))
    if start_steps > 0 and step < start_steps:
        rate *= start_factor ** (1 - step / start_steps)
    return rate


def march_step(step: int, fine_step: float, samples_per_diagonal: int,
               phases: Sequence[tuple[int | None, int]]) -> float:
    """Metres between a ray's samples at training step ``step``. ``phases`` are (samples per
    diagonal, until step) pairs in order: the first whose step is not reached and whose count is
    not null marches at the box's diagonal over that count where that is coarser; after the last,
    the fine step (``fine_step``, the diagonal over ``samples_per_diagonal``):

        step_k = diagonal / min(samples_per_diagonal, n_p)   (p the first phase with k < until_p)
        step_k = diagonal / samples_per_diagonal             (k past every phase)

    >>> phases = [(128, 128), (256, 1000)]  # the default: 4 times, then twice the fine step
    >>> march_step(0, 0.001, 512, phases), march_step(128, 0.001, 512, phases)  # a 0.512 m diagonal
    (0.004, 0.002)
    >>> march_step(1000, 0.001, 512, phases)  # 1 mm from step 1000 on
    0.001
    >>> march_step(0, 0.001, 512, [(None, 128), (256, 1000)]), march_step(0, 0.001, 128, phases)  # off; never finer
    (0.002, 0.001)
    """
    for count, until in phases:
        if count is not None and step < until:
            # not fine_step * n / n: for n = 96 that rounds, and the profiles' runs would move
            return fine_step if count >= samples_per_diagonal else fine_step * samples_per_diagonal / count
    return fine_step
