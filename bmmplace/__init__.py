"""bmmplace: multi-sensor place recognition with binary features and a Bernoulli mixture.

Stages (one module each): ``extract`` → ``binarise`` → ``fim`` (build-fim) → ``train``
(train-em) → ``match`` → ``evaluate``.  The HDF5 artifact schema lives in ``schema``.
"""
__version__ = "0.1.0"


def __getattr__(name):
    # Lazy: importing the package for the CLI should not pull in the model's dependencies.
    if name == "BernoulliMixture":
        from .model import BernoulliMixture
        return BernoulliMixture
    raise AttributeError(name)
