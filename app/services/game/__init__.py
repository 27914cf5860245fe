"""The live reference game: drawing and playing rounds (play), adaptive partners
(adaptation)."""
