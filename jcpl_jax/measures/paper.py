"""The paper's published numbers: to compare against, never to copy. `claims` checks each of the
paper's claims against ours by a CI of the difference.
"""

# Table 2: IQM of normalised scores, (interpolation, extrapolation, all)
IQM = {
    "cartpole": {"jcpl": (1.053, 1.085, 1.030), "predictive": (1.037, 1.005, 1.017)},
    "pendulum": {"jcpl": (1.013, -0.034, 0.384), "predictive": (0.468, -0.479, -0.104)},
    "mountaincar": {"jcpl": (0.321, -0.123, 0.092), "predictive": (0.579, 0.553, 0.589)},
    "ant": {"jcpl": (1.038, 1.064, 1.052), "predictive": (0.934, 0.946, 0.941)},
}
# Table 1: area under the training curve (the paper's own, undefined, units)
AUC = {
    "cartpole": {"hidden": 287170, "explicit": 283847, "predictive": 285018, "jcpl": 285528},
    "pendulum": {"hidden": -115649, "explicit": -80745, "predictive": -108771, "jcpl": -78892},
    "mountaincar": {"hidden": 1722, "explicit": 1104599, "predictive": 103512, "jcpl": 510677},
    "ant": {"hidden": 57552, "explicit": -20673, "predictive": 53651, "jcpl": 62282},
}
# Table 4: random-forest MSE of the context from the latent
LATENT_MSE = {
    "cartpole": {"predictive": 0.0013, "jcpl": 0.0003},
    "pendulum": {"predictive": 0.0006, "jcpl": 0.0008},
    "mountaincar": {"predictive": 24.89, "jcpl": 15.86},
    "ant": {"predictive": 1221.84, "jcpl": 1107.84},
}
