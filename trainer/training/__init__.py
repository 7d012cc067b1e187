"""Neural training (torch): the torch decoder and encoder (``models``), the neural fit and its checkpoints
(``neural``, ``neural_state``), the lobe decoder's fit and the torch closures (``lobes_torch``,
``closures_torch``), torch's thread count (``threads``). Imports ``trainer.core`` (and ``trainer.fitting``
where needed), never the CLI."""
