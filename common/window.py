"""The paper's window sizes, defined once: every stage's default C and H comes from here."""

CONTEXT_STEPS = 3  # C: observation steps the policy sees, the last one the current step
HORIZON = 7  # H: actions in a predicted chunk; the RGB target lies H steps past the current step
