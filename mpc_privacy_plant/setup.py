"""Build script of the ament_python package mpc_privacy_plant."""

from glob import glob

from setuptools import find_packages, setup

package_name = "mpc_privacy_plant"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    package_data={package_name: ["data/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="mpc-privacy developers",
    maintainer_email="dev@mpc-privacy.invalid",
    description="The plant (quadruple tank or any LTI model file) and the key-holding privacy proxy.",
    license="Apache-2.0",
    entry_points={"console_scripts": ["plant = mpc_privacy_plant.executables:plant", "proxy = mpc_privacy_plant.executables:proxy", "relay = mpc_privacy_plant.executables:relay"]},
)
