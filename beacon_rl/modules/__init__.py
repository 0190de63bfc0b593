"""Policy networks of beacon_rl. Importing the package registers every condition encoder."""

from beacon_rl.modules.particle_set_encoder import ParticleSetEncoder

__all__ = ["ParticleSetEncoder"]
