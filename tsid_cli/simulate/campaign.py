"""The flight-test programme and each test's inputs: the public names of `programme` (the
campaign file: `load_campaign`, `Test`, `Manoeuvre`, `select`, `test_seed`, ...) and `manoeuvres`
(the input signals: `schedule`, `Plan`, `spoilers`, `first_order`, ...), for the simulator's
modules and the tests that import them from here.
"""

from ..common.physics import G  # noqa: F401 - simulate.pilot reads it as campaign.G
from .manoeuvres import *  # noqa: F403
from .manoeuvres import __all__ as _signals
from .programme import *  # noqa: F403
from .programme import __all__ as _programme

__all__ = ["G", *_programme, *_signals]
