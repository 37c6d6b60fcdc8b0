"""How much two predictions of the same frames agree: the precondition of scale guidance."""
