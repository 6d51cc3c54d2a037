"""ament_python package: installs with pip (no ROS toolchain needed) or colcon."""

from glob import glob

from setuptools import find_packages, setup

package_name = "dgn_routing"

setup(
    name=package_name,
    version="0.1.0",
    description="Decentralized packet routing with DGN multi-agent RL, run as ROS 2 nodes",
    packages=find_packages(exclude=["test", "test.*", "benchmarks"]),
    # the shipped pretrained policies (dgn:dgn20, dgn:general): safetensors + JSON sidecar
    package_data={package_name: ["checkpoints/*.safetensors", "checkpoints/*.json", "checkpoints/*.md"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    python_requires=">=3.11",
    install_requires=[
        "numpy>=1.26",
        "networkx>=3.2",
        "pyyaml>=6.0",
        "matplotlib>=3.8",
        "tqdm>=4.66",
        "pettingzoo>=1.24",
        "gymnasium>=0.29",
        # exact pin: a newer or open range pulls a multi-GB CUDA build
        "torch==2.13.0",
        "safetensors>=0.4",
        "tensorboard>=2.14",
    ],
    extras_require={"test": ["pytest>=8"]},
    zip_safe=True,
    maintainer="dgn_routing maintainers",
    maintainer_email="maintainers@dgn-routing.dev",
    license="Apache-2.0",
    entry_points={"console_scripts": ["dgn-routing = dgn_routing.cli:main"]},
)
