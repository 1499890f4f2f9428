"""From scores and latents to the paper's measures: references and normalised scores, IQM with
CIs, profiles, AUC, differences and verdicts, latent analyses and interventions, figures,
tables and the paper's own numbers. Reads and writes files; never touches a device.
"""
