"""What the press and the controller share: the process facts, the topics and their fields, the objective
weights and their means."""
