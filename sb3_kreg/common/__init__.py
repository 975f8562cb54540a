from sb3_kreg.common.prior import Prior, check_prior_fits, load_prior, shipped_priors
from sb3_kreg.common.regularizer import KnowledgeRegularizer, huber_loss

__all__ = ["KnowledgeRegularizer", "Prior", "check_prior_fits", "huber_loss", "load_prior", "shipped_priors"]
