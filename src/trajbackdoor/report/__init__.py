"""Reports: scene plots (:mod:`.scenes`), dataset summaries (:mod:`.summary`), later metric figures."""
