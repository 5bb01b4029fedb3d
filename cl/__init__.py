"""OpenCL C sources of radfoam_cl, installed as ``radfoam_cl.kernels``."""
