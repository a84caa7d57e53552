"""Controller kinds: what each comparator of the study gives the one compiled MPC.

All kinds share Problem 1 and its compiled artefact; they differ only in the parameters
they hand it (``Controller.step``) and in whether the flight stack runs a learner for
them. CLI choices, the ``DFAV_CTRL_KIND`` parameter, the evaluation's labels, the demo and
the benches read this registry: a new kind is an entry here (plus its own module if it
needs new parts), nothing more.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ControllerKind:
    name: str                  # CLI / config value
    label: str                 # report and plot label
    param_index: int           # value of the DFAV_CTRL_KIND MAVLink parameter
    observer: bool             # the MPC gets the disturbance observer's estimate
    coefficients: bool         # the MPC gets the learned discrepancy coefficients
    learner: bool              # the flight stack runs the learner for it
    color: str                 # plot colour (matplotlib)
    description: str
    true_params: bool = False  # study only: the MPC gets the true plant's parameters


NOMINAL = ControllerKind("nominal", "Nominal MPC", 0, observer=False, coefficients=False,
                         learner=False, color="tab:green",
                         description="physics model only")
CFC = ControllerKind("cfc", "MPC-CFC", 1, observer=True, coefficients=False, learner=False,
                     color="tab:orange",
                     description="physics + disturbance observer (held over the horizon)")
PROPOSED = ControllerKind("proposed", "Proposed", 2, observer=False, coefficients=True,
                          learner=True, color="tab:blue",
                          description="physics + adaptive-SINDy discrepancy (the paper)")

LEARNED_DOB = ControllerKind(
    "learned-dob", "Learned + DOB", 3, observer=True, coefficients=True, learner=True,
    color="tab:purple",
    description="physics + learned discrepancy, and a disturbance observer on what it leaves")

# The study's reference row (issue: "an oracle row"): MPC-CFC flown with the true plant's
# parameters, which only a simulation knows, so the daemon refuses it. It knows nothing of
# the wind; the plant's actuator lag and the RK4 discretisation are in no model, so a
# learned model may beat it.
ORACLE = ControllerKind(
    "oracle", "Oracle (true params + DOB)", 4, observer=True, coefficients=False,
    learner=False, color="tab:gray", true_params=True,
    description="the true plant's parameters + the disturbance observer (study only)")

KINDS: dict[str, ControllerKind] = {k.name: k for k in (NOMINAL, CFC, PROPOSED, LEARNED_DOB,
                                                        ORACLE)}
# What a vehicle can fly (daemon, demo, benches, the DFAV_CTRL_KIND parameter): every kind
# that needs no knowledge of the true plant.
NAMES: tuple[str, ...] = tuple(k.name for k in KINDS.values() if not k.true_params)


def kind(name: str) -> ControllerKind:
    """The registered kind ``name``; a clear error naming the valid ones otherwise."""
    try:
        return KINDS[name]
    except (KeyError, TypeError):
        raise ValueError(f"controller kind must be one of {tuple(KINDS)}, got {name!r}"
                         ) from None


def by_param_index(index: int) -> ControllerKind:
    for k in (KINDS[n] for n in NAMES):
        if k.param_index == index:
            return k
    raise ValueError(f"no controller kind has DFAV_CTRL_KIND {index}")


def param_doc() -> str:
    """'0 nominal, 1 cfc, 2 proposed' for the parameter table."""
    return ", ".join(f"{k.param_index} {k.name}" for k in
                     sorted((KINDS[n] for n in NAMES), key=lambda k: k.param_index))
