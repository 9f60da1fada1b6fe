"""What reads the suite's stored records and writes the report: claims, the never-worse table,
gap and plan notes, figures and the markdown document.

Every name of :data:`__all__` is importable from here; a module is imported when one of its names is first
used, so that importing the package costs nothing and what a cache key hashes stays what is imported.
"""

from ocp.runtime.exports import lazy_exports

#: public name -> the module of this package that defines it
EXPORTS = {
    "paper_controller": "claims",
    "classical": "claims",
    "Claim": "claims",
    "ClaimDef": "claims",
    "Evidence": "claims",
    "gap_closed": "claims",
    "gather": "claims",
    "CLAIMS": "claims",
    "check": "claims",
    "metrics_table": "document",
    "write_report": "document",
    "REPORT_FILES": "document",
    "fig_vdc": "figures",
    "fig_ig": "figures",
    "fig_spectra": "figures",
    "fig_modulation": "figures",
    "fig_full_state": "figures",
    "fig_bound_traces": "figures",
    "fig_cost_distribution": "figures",
    "fig_bound_gap": "figures",
    "bound_gaps": "gaps",
    "bound_check": "gaps",
    "METRICS": "never_worse",
    "Worst": "never_worse",
    "plug_ins": "never_worse",
    "against": "never_worse",
    "worst_cases": "never_worse",
    "summary": "never_worse",
    "table": "never_worse",
    "DEFAULT_COSTLY": "plan",
    "choose": "plan",
    "parse_options": "plan",
    "build_tasks": "plan",
    "scenario_rows": "plan",
    "notes": "plan",
}
__all__ = [*EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
