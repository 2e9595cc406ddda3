"""One colour per method, for the figures and the dashboard alike.

Both draw the same methods side by side, so a method must look the same in a committed
PNG and in the browser.  The dashboard reads these from ``GET /methods`` instead of
keeping its own copy.
"""

from __future__ import annotations

from service.experiments.spec import known_methods

# appended methods go last, so the earlier methods keep their colours in committed figures
ORDER = ("casrl", "casrl-no-prior", "casrl-no-pretrain", "casrl-no-prioritized", "pets", "maml", "pcpo", "maml-no-pretrain",
         "oracle")
PALETTE = ("#d62728", "#ff7f0e", "#bcbd22", "#8c564b", "#1f77b4", "#2ca02c", "#9467bd", "#17becf", "#e377c2", "#7f7f7f")


#: the ceiling is no competitor: near-black, drawn dashed
ORACLE_COLOR = "#222222"


def color(method: str) -> str:
    """CASRL red, as in the paper; the oracle near-black; a method outside ``ORDER`` gets a colour from its name."""
    if method == "oracle":
        return ORACLE_COLOR
    i = ORDER.index(method) if method in ORDER else len(ORDER) + sum(map(ord, method))
    return PALETTE[i % len(PALETTE)]


def method_colors() -> dict[str, str]:
    """The colour of every method a spec may name, in the figures' order."""
    known = known_methods()  # sorted
    return {m: color(m) for m in [m for m in ORDER if m in known] + [m for m in known if m not in ORDER]}
