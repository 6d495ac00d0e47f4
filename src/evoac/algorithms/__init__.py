"""Algorithms: the contract, the learners, the ES strategies, the generic hybrids, and the
registry that names them with their presets (data, `presets/ALGO.toml`).

    algorithm   the contracts (`Algorithm`, `Learner`, `Strategy`) and the metric names
    a2c, ppo    the learners (the paper's episodic A2C and SB3's n-step A2C; PPO)
    strategies  ES strategies (ask / tell on flat parameters, fitness maximised)
    es          the ES algorithm over a strategy
    hybrids     the paper's hybrids over any learner (`VanillaHybrid`, `EvolutionaryHybrid`)
    registry    names -> `AlgorithmEntry` (config class, build, presets)
    presets     the preset data and its loader
"""
