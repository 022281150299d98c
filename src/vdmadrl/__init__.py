"""vdmadrl: value-decomposition multi-agent RL for propofol/remifentanil co-administration.

Reproduces VD-MADRL (Li et al., arXiv:2504.04765): two agents dose propofol and
remifentanil every 30 s, a value-decomposition mixer combines their values, and a
random-forest patient model fitted on VitalDB trajectories is the training environment.

Packages, lowest floor first (``docs/ARCHITECTURE.md``): the modules ``io``, ``signals``,
``seeds``, ``checks`` and ``registry``; ``data`` and ``stages``; ``physiology``; ``sim``;
``marl``; ``eval``; ``config``; ``commands``; ``pipeline``; ``cli``.
"""

__version__ = "0.1.0"
