"""The observation and batch contract between the training data, the evaluator and the policy
(docs/ARCHITECTURE.md, "Observation / batch contract"): its keys, as names instead of string literals.
Values are raw physical quantities; the policy owns normalization."""

PRIMARY_TOKENS = "primary_tokens"  # (B, C, 1 + P, D) frozen tokens of the agentview camera, CLS first
WRIST_TOKENS = "wrist_tokens"  # (B, C, 1 + P, D) the same for the eye-in-hand camera
STATE_EE = "state_ee"  # (B, C, 6) eef position + axis-angle
STATE_GRIPPER = "state_gripper"  # (B, C, 2) finger positions
TEXT_EMBEDS = "text_embeds"  # (B, E) CLIP text embedding of the instruction
ACTIONS = "actions"  # (B, H, 7) action chunk a_i .. a_{i+H-1}; training batches only
RGB_TARGET = "rgb_target"  # (B, 2 R, Q) RGB patches at step i + H, primary then wrist; training batches only

CAMERAS = (PRIMARY_TOKENS, WRIST_TOKENS)
STATES = (STATE_EE, STATE_GRIPPER)
OBSERVATION = (*CAMERAS, *STATES, TEXT_EMBEDS)  # what the policy acts on
