"""twin.learn: the ViT-LSTM of the paper, its two ablations, mixed real + sim training, the policy.

* ``model``      ``TactileModel(ModelConfig(kind="vit_lstm"|"lstm_only"|"vit_only"))``: ``encode``,
                 ``step``, ``forward`` (one tick), ``forward_sequence`` (batched encoder + cell unroll).
* ``normalizer`` per-channel [0.1, 0.9] bounds fitted on the training split, JSON next to checkpoints.
* ``data``       sources with mixing weights (``MixingSampler``), train/val split, padded batches.
* ``loss``       eq. 4-5 of the paper, masked for padding.
* ``train``      ``twin train --config training/<name>.toml`` (``TrainConfig``, ``train``).
* ``policy``     ``PolicyController`` / ``load_policy`` (the Controller protocol; no PyBullet).
* ``analysis``   ``twin analyze``: attention per finger (Fig. 6), PCA of the LSTM state (Figs. 5, 7).
* ``synthetic``  synthetic trial sets on disk (``twin.data.synthetic``'s trials) for the smoke config.
Heavy imports (torch) happen in the submodules only.
"""
