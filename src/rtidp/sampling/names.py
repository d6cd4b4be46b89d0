"""The sampling vocabulary as plain data (no torch), so the CLI can offer it as choices before importing anything."""

GUESS_MODES = ("raw", "renoise")  # RTI's guess: the shifted chunk itself (the paper's) or re-noised to K'
STEP_KINDS = ("ddpm", "ddim")  # the scheduler of a denoising step
TAILS = ("repeat", "extrapolate")  # how the shifted chunk's end is filled
EXECUTE = ("one", "chunk")  # RTI's actions per prediction when none is given: one, or the policy's own chunk
PRESET_NAMES = ("default", "paper", "closed")  # SamplerSpec's named starting points (factory.PRESETS)
TUNE_CRITERIA = ("empirical", "deviation", "bound", "local")  # what tune-k's tolerance bounds (theory.tune)
FLOW_SOLVERS = ("euler", "midpoint")  # a flow policy's ODE solver: its cold samplers, and RTI-flow's steps
