"""``ultrahit dagger``: rounds of learned-policy rollouts labelled by the expert (:mod:`.rollout`),
aggregation and retraining (:mod:`.loop`), and the round report (:mod:`.report`)."""
