"""The master's built-in schemes, in one table: what each is, for everything that must know.

A scheme's behaviour is its branch of `control` (master/controllers.py); its
gains are its table in the master's config (master/config.py). This table
is what the rest of telemu asks: which names master.configuration accepts,
which schemes predict (their model delay follows the adaptive regulator's
switches, master/adaptive.py), which may run with the adaptive regulator
at all, and what `telemu design` analyses of each (telemu/design.py's
SchemeDesign). docs/controllers.md walks through adding one.
"""

from __future__ import annotations

from dataclasses import dataclass

PID_ON_FEEDBACK, SP, ASP, SMO, CDOB, WAVE = range(6)
"""Each scheme's code, as `control` tells them apart."""


@dataclass(frozen=True)
class Scheme:
    name: str
    code: int
    predicts: bool
    """It compares the feedback with its delay-free model delayed by the round trip (a Smith
    predictor): with the adaptive regulator, that delay follows the switches (master/adaptive.py)."""
    adaptive: bool
    """It may run with regulator.mode = "adaptive": its loop does not assume a fixed round trip."""
    what: str
    """One line for the docs and the errors."""
    design: str
    """What `telemu design` analyses of it: a telemu.design.SchemeDesign, as "module:name" (telemu
    design imports it; the cores never do)."""


SCHEMES = {s.name: s for s in (
    Scheme("asp", ASP, predicts=True, adaptive=True, what="Astrom's Smith predictor (the paper's §4.1)",
           design="telemu.design:ASP"),
    Scheme("smo", SMO, predicts=False, adaptive=False, what="the sliding-mode observer (the paper's §4.2)",
           design="telemu.design:SMO"),
    Scheme("sp", SP, predicts=True, adaptive=True, what="the classic Smith predictor", design="telemu.design:SP"),
    Scheme("pid", PID_ON_FEEDBACK, predicts=False, adaptive=True, what="PID on the raw delayed feedback",
           design="telemu.design:PID"),
    Scheme("cdob", CDOB, predicts=False, adaptive=True, what="the communication disturbance observer",
           design="telemu.design:CDOB"),
    Scheme("wave", WAVE, predicts=False, adaptive=False, what="wave variables", design="telemu.design:WAVE"),
)}
PLUGIN = "plugin"
"""master.configuration for a user's own controller (docs/controllers.md); not a built-in scheme."""
CONFIGURATIONS = (*SCHEMES, PLUGIN)
"""Every value master.configuration accepts."""
