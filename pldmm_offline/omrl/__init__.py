"""Offline meta-RL baselines of the PLDMM paper (§5.2, Figs. 3-4) that learn policies, not
dynamics models, so they do not fit the TaskInference seam (:mod:`pldmm_offline.methods`):
their own small seam is :class:`~.protocol.OfflineMetaPolicy`. FOCAL: :mod:`.focal`; MACAW:
:mod:`.macaw`; MerPO: :mod:`.merpo`.

- :mod:`.protocol`: the seam (:class:`~.protocol.OfflineMetaPolicy`, :class:`~.protocol.Resumable`);
- :mod:`.registry`: the methods by code (:data:`~.registry.CODES`), the only importer of
  :mod:`.focal`, :mod:`.macaw` and :mod:`.merpo`.

This file imports nothing, so importing one method does not load the others.
"""
