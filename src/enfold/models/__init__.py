"""Model definitions: encoder, text encoder, generator, VAE, heads, flow matching, losses, the Enfold model."""
