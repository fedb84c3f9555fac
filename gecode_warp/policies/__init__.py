"""Networks over the limbs of each robot: the MoSAT stack and BodyGen's policy and critic [12.2]."""

from .bodygen import BodyGenCritic, BodyGenPolicy
from .transformer import LimbTransformer

__all__ = ["BodyGenCritic", "BodyGenPolicy", "LimbTransformer"]
