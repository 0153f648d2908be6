"""FTP-1 data pipeline: the zarr contract, samples, normalisation, mixtures and the Grain input pipeline.

Modules (one job each): ``zarr_io`` (reader/writer of the on-disk contract), ``codecs`` (numcodecs /
imagecodecs registration), ``resize`` (OpenCV-exact bilinear), ``sample`` (one FTP-1 sample from an episode),
``normalize`` (FTP-1 stats files and pure normalize/unnormalize), ``norm_stats`` (streamed stats), ``config``
(``DataConfig``), ``mixture`` (``configs/data/`` mixtures, sampling scales, FTP-1 dataset configs), ``source``
(one domain as a random-access source), ``pipeline`` (one-domain device batches, Grain, resumable),
``trainer_batch`` (the trainer's batch form, no Grain), ``loader`` (the trainer's iterator), ``generate``
(synthetic datasets), ``video`` (mp4 frames by timestamp, PyAV, pooled decoders), ``lerobot_format`` (LeRobot
v2.1 / v3.0 on disk) and ``lerobot`` (a LeRobot dataset through a mapping file, as an FTP-1 store). The tactile
sensor registry is ``ftp1_jax.embodiment.sensors``. See ``docs/data.md``.
"""
