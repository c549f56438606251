"""The closed loop: state, one kernel (``kernel``), controllers, stresses, the in-scan metrics, batching, inputs
and ``simulate``. Imports only ``jaxdelay.model`` and below."""
