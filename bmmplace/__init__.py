"""bmmplace: multi-sensor place recognition with binary features and a Bernoulli mixture.

Layout (imports run downwards): ``cli`` → ``pipeline`` → ``stages`` (one module per command:
``extract``, ``binarise``, ``build_fim``, ``train_em``, ``match``, ``evaluate``) → ``evaluation``
(ground truth, metrics, baselines, combinations, report), ``model`` (the mixture and eq. 4),
``features`` (SIFT and Algorithm 1, laser blocks), ``io`` (readers of logs and image folders)
→ ``schema`` (the HDF5 layout), ``config``, ``errors``.
"""

__version__ = "0.1.0"


def __getattr__(name):
    # Lazy: importing the package for the CLI should not pull in the model's dependencies.
    if name == "BernoulliMixture":
        from bmmplace.model.mixture import BernoulliMixture

        return BernoulliMixture
    raise AttributeError(name)
