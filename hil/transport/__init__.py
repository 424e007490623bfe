"""The transport: ``--bus`` specs to python-can buses (:mod:`~hil.transport.connect`) and the
embedded bus (:mod:`~hil.transport.multicast`, the python-can interface ``udp_loopback``), chosen
over python-can-remote's hub and python-can's stock ``udp_multicast`` on ``hil bench latency``."""
