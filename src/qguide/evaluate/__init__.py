"""The paper's evaluation protocol (Sec. 5): Table 1, its figures and the run report.

The protocol's public functions are re-exported here, so ``qguide.evaluate.protocol.<name>`` keeps working.
"""

from qguide.evaluate import protocol as _protocol
from qguide.evaluate.protocol import *  # noqa: F401,F403

__all__ = [n for n, v in vars(_protocol).items() if not n.startswith('_')
           and getattr(v, '__module__', _protocol.__name__) == _protocol.__name__]
