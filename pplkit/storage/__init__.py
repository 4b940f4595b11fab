"""The file schema and its readers and writers: the one contract between the stages.

Every stage writes and reads its files through this package: :mod:`~pplkit.storage.schema`
(every array of schema v1, as in docs/SCHEMA.md), :mod:`~pplkit.storage.h5` (the public names
of safe HDF5 reading and atomic writing, from :mod:`~pplkit.storage.sources`,
:mod:`~pplkit.storage.chunking`, :mod:`~pplkit.storage.writer`, :mod:`~pplkit.storage.safe_open`
and :mod:`~pplkit.storage.reader`), :mod:`~pplkit.storage.views` (on-disk arrays),
:mod:`~pplkit.storage.rollouts` (:class:`Rollouts`, the output of record),
:mod:`~pplkit.storage.labels` (:class:`Labels`, the output of label),
:mod:`~pplkit.storage.validate` (``pplkit validate``; with the loader it shares
:mod:`~pplkit.storage.file_checks`), :mod:`~pplkit.storage.atomic`,
:mod:`~pplkit.storage.checksums` and :mod:`~pplkit.storage.spaces`.

Storage imports no stage (docs/ARCHITECTURE.md): a file can be read, checked and written
without the code that made it.
"""
