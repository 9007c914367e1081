"""The 2D silo: its walls and filling (:mod:`.geometry`), the fill-then-discharge protocol
(:mod:`.protocol`) and the measures of a discharge (:mod:`.measure`)."""
