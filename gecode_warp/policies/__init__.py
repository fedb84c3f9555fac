"""Networks over the limbs of each robot: the MoSAT stack and BodyGen's policy and critic [12.2],
optionally conditioned on a Morphogene through AdaConcat (GeCode [13.3])."""

from .bodygen import BodyGenCritic, BodyGenPolicy, GeneConditioning
from .transformer import LimbTransformer

__all__ = ["BodyGenCritic", "BodyGenPolicy", "GeneConditioning", "LimbTransformer"]
