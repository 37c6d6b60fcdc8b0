"""One-off studies: each folder answers one question once (a tune, a replay, a diagnosis) and holds
its script(s), its results and a README with the question, the command and the answer."""
