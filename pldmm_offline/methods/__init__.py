"""How a method learns and infers the task (§4, §5.2, §5.6): PLDMM, its ablations and the
paper's baselines behind one seam.

- :mod:`.protocol`: the :class:`~.protocol.TaskInference` Protocol and its vocabulary;
- :mod:`.registry`: every method by code (the only module that imports the implementations);
- :mod:`.pldmm`: PLDMM with the transformer or the MLP encoder (Table 3);
- :mod:`.ablations`: the supervised encoder, the one-hot code and the oracle (Table 4);
- :mod:`.cadm`, :mod:`.persim`: Vanilla/PE-TS CaDM and PerSim/PerSim-M (§5.2).

This file imports nothing, so importing one implementation does not load the others.
"""
