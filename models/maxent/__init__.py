"""Maximum-entropy inverse optimal control: partition functions, learning θ, the convergence margin,
residuals, latent types, attribute features, turn and destination inference."""
