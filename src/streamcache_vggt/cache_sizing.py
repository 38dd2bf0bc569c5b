"""How many slots the cache's storage reserves: every sizing rule in one place (`docs/cache.md`, "Storage").

`cache_budget` decides how many tokens each layer may *keep* (the budgets); this module decides how many slots the
storage *holds* to keep them, from those budgets and the tokens of one step. Issue 21's bar is memory = what is
stored: within 1.10x of the stored tokens plus one step (unbounded buffers), budget + one step + a little slack
(the shared pool), 1.05x (a layer's own bounded buffers). Every rule reads Python ints only, so sizing adds no host
synchronisation.
"""

from __future__ import annotations

#: Growth of a full buffer: 10 % of what it must hold, plus one step (within 1.10x of the stored tokens).
GROWTH_DIVISOR = 10
#: The smallest growth step (the camera caches add one entry per frame: do not regrow every other frame).
MIN_GROWTH_STEP = 16
#: Moving budgets (the ``dynamic`` split) give the shared pool a slack of ``(stored + P) // 40`` slots at a repack,
#: at most ``(budget + P) // 40`` (2.5 %): what the layers whose budget rose before layer ``l`` took is what that
#: layer finds missing; past the slack it detours, and only past slack + one frame does the pool grow.
SLACK_DIVISOR = 40
#: A layer with bounded buffers of its own (its block runs on another device than the pool) may hold 1/20 more than
#: its budget + one step, so that a budget moving by a few tokens does not reallocate it.
OWN_SLACK_DIVISOR = 20


def grown_capacity(needed: int, step: int) -> int:
    """Slots a full buffer grows to when it must hold ``needed``: ``needed + needed // 10 + max(step, 16)``, so it
    never holds more than 1.1x its tokens plus one step, and each token is copied about ten times in its life."""
    return needed + needed // GROWTH_DIVISOR + max(step, MIN_GROWTH_STEP)


def capped_growth(needed: int, step: int, limit: int | None) -> int:
    """`grown_capacity`, but at most ``limit`` slots (never fewer than ``needed``); ``limit=None``: no cap."""
    capacity = grown_capacity(needed, step)
    return capacity if limit is None else max(needed, min(capacity, limit))


def reservation(max_layer_budget: int, step_tokens: int) -> int:
    """The most slots one bounded layer can need in a step: its largest budget plus the step's new tokens (what a
    static-shape window allocates at once)."""
    return max_layer_budget + step_tokens


def own_buffer_limit(budget: int, step_tokens: int, reserve_tokens: int) -> int:
    """The most slots a layer's own bounded buffers may hold this step: budget + one step plus 1/20 of that, at
    most its reservation; after a compression a buffer above it is trimmed back to it."""
    target = budget + step_tokens
    return min(target + target // OWN_SLACK_DIVISOR, reserve_tokens)


def pool_slack(budget: int, step_tokens: int, moving: bool) -> int:
    """The shared pool's slack for budgets that move between layers (none for fixed budgets)."""
    return (budget + step_tokens) // SLACK_DIVISOR if moving else 0


def pool_limit(budget: int, step_tokens: int, slack: int) -> int:
    """The capacity the shared pool may grow to by amortised growth: budget + one step + slack."""
    return budget + step_tokens + slack


def pool_capacity_bound(budget: int, max_layer_budget: int, num_layers: int, step_tokens: int, moving: bool) -> int:
    """The most slots the shared pool can ever hold for steps of at most ``step_tokens``: a repack sizes it to at
    most the larger of its limit and what is stored plus the flowing room, and no layer stores more than the
    largest budget (`SharedKVPool.repack`)."""
    slack = pool_slack(budget, step_tokens, moving)
    return max(pool_limit(budget, step_tokens, slack), num_layers * max_layer_budget + step_tokens + slack)


def flowing_room(slack: int, stored: int, new_tokens: int) -> int:
    """The free slots a repack leaves after the layer whose step comes next: the step's tokens plus the slack, the
    slack scaled down to what is stored (a short stream at a large budget holds what it stores, not 2.5 % of the
    budget)."""
    return new_tokens + min(slack, (stored + new_tokens) // SLACK_DIVISOR)


def pool_growth_room(budget: int, length: int, new_tokens: int) -> int:
    """Growth room a repack leaves after a pooled layer still below its budget: amortised growth, up to its
    budget."""
    return min(max(0, budget - length), grown_capacity(length + new_tokens, new_tokens) - length)


__all__ = [
    "GROWTH_DIVISOR",
    "MIN_GROWTH_STEP",
    "OWN_SLACK_DIVISOR",
    "SLACK_DIVISOR",
    "capped_growth",
    "flowing_room",
    "grown_capacity",
    "own_buffer_limit",
    "pool_capacity_bound",
    "pool_growth_room",
    "pool_limit",
    "pool_slack",
    "reservation",
]
