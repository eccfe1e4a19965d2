"""The paper's study: experiment definition, batched runs, records and figures."""
