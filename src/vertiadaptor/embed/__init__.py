"""Embed stage: terrain codes from sliced-Wasserstein autoencoders (Kolouri et al., 2018).

Public surface::

    TerrainEncoder(elevation_ckpt, semantic_ckpt)   .encode_poses(world, poses (B, 6)) -> (B, 128)
    EmbeddingField.build(encoder, world, FieldConfig(...))   field(poses (K, 6)) -> (K, 128)
    encode_dataset(store, encoder)                  cache codes of every logged pose (key = encoder.key)
    SWAETrainConfig, train_swae                     train one SWAE on a dataset
    SWAE, SWAEConfig, load_swae, save_swae          the model and its checkpoints
    sliced_wasserstein                              SW_p^p between two samples (differentiable)
    probe_embeddings(store, encoder, ProbeConfig()) quality check: linear probes of the codes on unseen
                                                    worlds, reconstruction error per class
    fit_linear_probe, probe_report                  the probe (multinomial logistic regression, L-BFGS)

CLI: ``vertiadaptor embed train|encode|show|probe`` (``vertiadaptor.embed.commands``).
"""

from .encoding import TerrainEncoder, encode_dataset
from .field import EmbeddingField, FieldConfig
from .linear_probe import fit_linear_probe, probe_report
from .probe import ProbeConfig, probe_embeddings
from .sliced_wasserstein import sliced_wasserstein
from .swae import SWAE, SWAEConfig, load_swae, save_swae
from .training import SWAETrainConfig, train_swae

__all__ = ["TerrainEncoder", "encode_dataset", "EmbeddingField", "FieldConfig", "sliced_wasserstein", "SWAE",
           "SWAEConfig", "load_swae", "save_swae", "SWAETrainConfig", "train_swae", "ProbeConfig", "fit_linear_probe",
           "probe_embeddings", "probe_report"]
