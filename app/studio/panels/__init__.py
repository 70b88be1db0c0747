"""One panel per capture step, in order."""
