# dfav: one image for the daemon (dfav-fc), the virtual vehicle (dfav-sim) and the ground
# tools (dfav-gcs). Build from the repository root:  docker build -f docker/Dockerfile .
FROM python:3.11-slim

# gcc: the MPC compiles its stage-mapped QP data to C once and caches the shared object.
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 dfav
WORKDIR /opt/dfav
COPY pyproject.toml README.md ./
COPY dfav_fc ./dfav_fc
COPY sim_bridge ./sim_bridge
COPY ground_tools ./ground_tools
RUN pip install --no-cache-dir . && rm -rf /root/.cache
# The native HPIPM (BLASFEO for AVX2 and FMA) into /usr/local/share/dfav/hpipm; a CPU
# without them, or a build without the index, runs CasADi's HPIPM (qp_solver = auto).
RUN dfav-fc hpipm install --optional && rm -rf /root/.cache

USER dfav
# DFAV_MARCH=portable: the MPC's C code is compiled for the architecture's default target,
# not -march=native, so the image runs on any CPU of its architecture (a native object is
# cached per CPU and would be compiled anew on another one).
ENV DFAV_CACHE_DIR=/home/dfav/.cache/dfav \
    DFAV_MARCH=portable \
    PYTHONUNBUFFERED=1
# Compile the MPC's C code at build time so containers start in milliseconds.
RUN python -c "from dfav_fc.core.params import VehicleParams; \
from dfav_fc.core.setpoints import HoldReference; \
from sim_bridge.lockstep import make_loop; \
make_loop('proposed', HoldReference((0.0, 0.0, -50.0)), VehicleParams())"

EXPOSE 14560/udp 14561/udp 14580/udp 9090 9876
ENTRYPOINT []
CMD ["dfav-fc", "--help"]
