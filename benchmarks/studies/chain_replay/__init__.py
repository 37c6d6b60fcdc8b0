"""Where tracked-cameras' anchoring chain loses its scale, and what fusing it with the model's scale gives."""
