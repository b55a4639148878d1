"""Planning: waypoint proposers, the MPC safety filter and the controller (never imports sim).

Importing this package registers ``proposer``/``pursuit``, ``ibvs``, ``flow``; ``safety``/``mpc``,
``none``; ``controller``/``velocity``.
"""

from comatrack.planning import controller, flow_proposer, ibvs, mpc, passthrough, pursuit  # noqa: F401  (registration)
