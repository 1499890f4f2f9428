"""What the learned encoders encode (Table 4): how well a random forest recovers the context
value from the latent, by 5-fold cross-validated mean squared error, per seed.

Latents are those the agent held at the end of each evaluation episode (`evaluate.Evaluation`),
shaped [seeds, contexts, episodes, latent]; the target is the eval context value, raw (in the
feature's unit), so MSEs of different envs are on different scales.
"""

from __future__ import annotations

import numpy as np


def latent_mse(latents: np.ndarray, contexts: np.ndarray, folds: int = 5, seed: int = 0,
               n_estimators: int = 100) -> np.ndarray:
    """[seeds] cross-validated MSE of RandomForestRegressor(latent) -> context, one per seed."""
    from sklearn.ensemble import RandomForestRegressor
    from sklearn.model_selection import KFold, cross_val_score

    latents = np.asarray(latents, np.float64)
    seeds, num_contexts, episodes, size = latents.shape
    y = np.repeat(np.asarray(contexts, np.float64), episodes)
    out = np.empty(seeds)
    for s in range(seeds):
        x = latents[s].reshape(num_contexts * episodes, size)
        forest = RandomForestRegressor(n_estimators=n_estimators, random_state=seed + s, n_jobs=-1)
        cv = KFold(n_splits=folds, shuffle=True, random_state=seed + s)
        out[s] = -np.mean(cross_val_score(forest, x, y, cv=cv, scoring="neg_mean_squared_error"))
    return out
