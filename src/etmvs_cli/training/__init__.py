"""Training ET-MVSNet on depth ground truth.

- :mod:`.synth`: procedural training scenes with exact ray-cast depth (``etmvs synth``);
- :mod:`.datasets`: the DTU, BlendedMVS and MVSNet layouts over one sample builder;
- :mod:`.loss`, :mod:`.metrics`, :mod:`.schedule`, :mod:`.sampler`: the recipe's parts;
- :mod:`.trainer`: the training loop (``etmvs train``); :mod:`.plot`: the curves;
  :mod:`.export`: a checkpoint to ship.
"""
