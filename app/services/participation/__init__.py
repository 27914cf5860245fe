"""A participant's way through a study: entering it (entry), their group and slot
(assignment), their run's trials and answers (runs), finishing (completion). Starting a run
is ``app.services.start``, above this package and the game."""
