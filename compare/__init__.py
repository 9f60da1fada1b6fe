"""The comparison suite: :mod:`compare.run` runs controllers on scenarios (what enters the run key),
:mod:`compare.report` reads the stored records and writes the report (tables, claims, figures).
"""
