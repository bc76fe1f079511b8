"""Size limits enforced by decoders (documented in SPEC.md, "Limits").

A server may configure smaller or larger limits and advertises its own in ``ServerStatus.limits``;
clients that need more should split their batches. Defaults are sized for one H100-class GPU:
2^24 evaluations of the paper's MLP take a few hundred ms, 64 MiB is ~25 ms on 25 Gbit/s.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

from protocol.errors import InvalidArgumentError

MiB = 1 << 20
# The longest duration any timeout may state (s): a day. inf overflows Zenoh's Duration, and more
# than threading.TIMEOUT_MAX (~9.2e9 s) the queues' waits.
MAX_TIMEOUT_S = 86_400.0


@dataclass(frozen=True)
class Limits:
    max_payload_bytes: int = 16 * MiB   # any decoded request/topic payload  [bytes]
    max_reply_bytes: int = 64 * MiB     # decoded reply, and estimated reply of a query  [bytes]
    max_configs: int = 65_536           # B: configurations per query
    max_points: int = 65_536            # P: points per query
    max_evaluations: int = 1 << 24      # B*P (GRID, MIN) or B (PAIRS)
    max_dof: int = 64                   # joints of any state / command
    max_spheres: int = 65_536           # spheres per ObstacleSet (and clouds per ObstacleSet)
    max_cloud_points: int = 1 << 20     # points over all clouds of an ObstacleSet
    max_string_bytes: int = 256         # ids, names, frames (UTF-8)
    max_text_bytes: int = 1 * MiB       # LoadScenario.text, error messages

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InvalidArgumentError(f"Limits.{f.name}: expected a positive int, got {v!r}")


DEFAULT_LIMITS = Limits()
