"""Stage three: closed-loop LIBERO evaluation (docs/DESIGN.md, "Evaluation protocol").

`runner` drives episodes over a pool of simulator worker processes (`workers`); `agent` is the policy side
(frames encoded once, rolling context, receding horizon, `ensemble`); `results` is the resumable episode log
and summary; `recording` writes per-episode mp4 and MCAP files.
"""
