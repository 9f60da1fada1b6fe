"""What reads the suite's stored records and writes the report: claims, the never-worse table,
gap and plan notes, figures and the markdown document.
"""

from ocp.runtime.exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, __file__)
