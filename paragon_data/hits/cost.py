"""What a batch costs: pay per assignment, the platform's fee, and the hourly rate it comes to
beside the fair rate."""

from __future__ import annotations

from decimal import ROUND_CEILING, ROUND_HALF_UP, Decimal
from typing import Any

from paragon_data.config import HitsConfig

FEE_RULE = (
    "MTurk commission: 20% of the reward per assignment, 40% when a HIT has 10 or more assignments "
    "(20% plus 20%); at least $0.01 per assignment"
)
FAIR_RATE_SOURCE = "Crowdsourcing Wage Pledge"


# --- cost -------------------------------------------------------------------------------------


def _cents(value: Decimal) -> Decimal:
    return value.quantize(Decimal("0.01"), rounding=ROUND_HALF_UP)


def cost_estimate(config: HitsConfig, n_hits: int) -> dict[str, Any]:
    """Rewards, MTurk fees and the hourly pay implied at ``seconds_per_pair``; a warning under the fair rate."""
    return pay_estimate(
        reward_usd=config.reward_usd,
        assignments=config.assignments,
        units_per_hit=config.pairs_per_hit,
        seconds_per_unit=config.seconds_per_pair,
        fair_hourly_usd=config.fair_hourly_usd,
        n_hits=n_hits,
    )


def pay_estimate(
    *,
    reward_usd: float,
    assignments: int,
    units_per_hit: int,
    seconds_per_unit: float,
    fair_hourly_usd: float,
    n_hits: int,
    unit: str = "pair",
) -> dict[str, Any]:
    """The cost of a batch of ``n_hits`` HITs of ``units_per_hit`` units (``unit`` names them:
    "pair" for write batches, "unit" for verify batches): rewards, MTurk fees (``FEE_RULE``), the
    hourly pay implied at ``seconds_per_unit`` and, under ``fair_hourly_usd``, a warning naming
    the reward that would meet it."""
    reward = _cents(Decimal(str(reward_usd)))
    fee_rate = Decimal("0.40") if assignments >= 10 else Decimal("0.20")
    fee = max(Decimal("0.01"), _cents(reward * fee_rate))
    total_assignments = n_hits * assignments
    seconds_per_assignment = seconds_per_unit * units_per_hit
    hourly = float(reward) * 3600.0 / seconds_per_assignment
    fair = Decimal(str(fair_hourly_usd))
    fair_reward = (fair * Decimal(str(seconds_per_assignment)) / Decimal(3600)).quantize(
        Decimal("0.01"), rounding=ROUND_CEILING
    )
    warning = None
    if hourly < fair_hourly_usd:
        warning = (
            f"a reward of ${reward} for {units_per_hit} {unit}(s) at {seconds_per_unit:g} s per {unit} "
            f"pays ${hourly:.2f}/h, under the fair rate of ${fair}/h ({FAIR_RATE_SOURCE}); "
            f"a reward of at least ${fair_reward} per assignment would meet it"
        )
    return {
        "currency": "USD",
        "reward_per_assignment": float(reward),
        "assignments_per_hit": assignments,
        "hits": n_hits,
        "assignments": total_assignments,
        "rewards_total": float(reward * total_assignments),
        "fee_rule": FEE_RULE,
        "fee_rate": float(fee_rate),
        "fee_per_assignment": float(fee),
        "fees_total": float(fee * total_assignments),
        "total": float((reward + fee) * total_assignments),
        f"seconds_per_{unit}": seconds_per_unit,
        "seconds_per_assignment": seconds_per_assignment,
        "hourly_pay_usd": round(hourly, 2),
        "fair_hourly_usd": fair_hourly_usd,
        "fair_rate_source": FAIR_RATE_SOURCE,
        "reward_for_fair_pay": float(fair_reward),
        "warning": warning,
    }
