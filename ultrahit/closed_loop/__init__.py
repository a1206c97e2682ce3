"""Training programs that roll policies out closed loop: DAgger (:mod:`.dagger`) and the Stop
Model refit on the policy's own rollouts (:mod:`.stop_refit`, :mod:`.stop_replay`)."""
