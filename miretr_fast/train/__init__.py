"""Training of the MIRETR model (:class:`Trainer`, ``miretr-fast train``)."""
from .trainer import LOSS_KEYS, ProgressBar, Trainer, init_distributed, seed_everything
from .validation import RegistrationValidation

__all__ = ["LOSS_KEYS", "ProgressBar", "RegistrationValidation", "Trainer", "init_distributed", "seed_everything"]
