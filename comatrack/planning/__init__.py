"""Planning: waypoint proposers, the MPC safety filter and the controller (never imports sim)."""
