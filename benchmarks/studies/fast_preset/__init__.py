"""The fast preset against paper: guidance time, metrics, and where their consistency differs."""
