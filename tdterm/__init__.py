"""tdterm: terminal-value handling in TD learning, after Kobayashi's underestimated-terminal-value paper.

Importing ``tdterm`` is cheap; torch and the simulators load only in the modules that need them.
"""

__version__ = "0.1.0"
